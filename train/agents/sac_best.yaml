# SAC on [z, h] tuned to drive within 300,000 frames on 2 CPU cores (`sb3-wm train sac --config sac_best`).
# Not in the paper; results/ holds what it scored and docs/experiments/sac.md how each setting was chosen.
algo: sac

timesteps: 150000          # decisions: 300,000 frames with action_repeat 2
action_repeat: 2           # each action held for 2 frames (RL Baselines3 Zoo's frame skip); part of the agent:
                           # selection, evaluate, play and collect repeat too
n_steps: 3                 # 3-step returns (SB3's NStepReplayBuffer), cut at an episode's end
n_envs: 8
vec_env: subproc
learning_rate: 7.3e-4      # RL Baselines3 Zoo's SAC/TQC rate for continuous control
buffer_size: 300000
batch_size: 256
learning_starts: 5000
tau: 0.02                  # faster target updates, as the Zoo's
gamma: 0.99                # about 0.995 per frame at 2 frames a decision
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions (the CPU budget)
ent_coef: auto             # target entropy: SB3's auto (-3)
use_sde: false
deterministic: false       # act by sampling, seeded per episode; `evaluate --deterministic` overrides

action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the policy's centre
no_progress_patience: 100  # training only: end an episode after 100 frames without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100, so that stopping is not a cheap way out
skipped_tile_penalty: 10.0 # training only: a charge per skipped tile ...
skipped_tile_charge: skip  # ... at the step that leaves it behind, paid back if the car visits it later

features_dim: 512          # the paper's 512 layer in front of actor and critics
pi_arch: [256, 256]
qf_arch: [256, 256]

eval_every: 25000          # decisions between model-selection checks
eval_episodes: 10
