# SAC on [z, h] as sac_repeat2 with 3-step returns (`sb3-wm train sac --config sac_nstep3`): each critic target sums
# up to 3 decisions' rewards before it bootstraps. Not in the paper; docs/results.md gives what it measured: over
# three seeds 820.4, 808.9 and 749.9, a mean of 793.1 against sac_repeat2's 740.1 (634.7, 893.9, 691.7).
algo: sac

timesteps: 100000          # decisions (SB3's steps): 200,000 frames
n_envs: 8
vec_env: subproc
learning_rate: 7.3e-4      # RL Baselines3 Zoo's SAC/TQC rate for continuous control
buffer_size: 300000
batch_size: 256
learning_starts: 5000
tau: 0.02                  # faster target updates, as the Zoo's
gamma: 0.99                # per decision: about 0.995 per frame
n_steps: 3                 # n-step returns (SB3's NStepReplayBuffer), cut at an episode's end
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions (the CPU budget)
ent_coef: auto
target_entropy: null       # SB3's auto (-3)
use_sde: false
action_repeat: 2           # part of the agent: selection, evaluate, play and collect repeat too

action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the policy's centre
no_progress_patience: 100  # training only: end an episode after 100 frames (50 decisions) without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100, so that stopping is not a cheap way out

features_dim: 512          # the paper's 512 layer in front of actor and critics
pi_arch: [256, 256]
qf_arch: [256, 256]

eval_every: 25000          # decisions
eval_episodes: 10
