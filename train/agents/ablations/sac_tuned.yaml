# Ablation of sac_best (`--config ablations/sac_tuned`): SAC on [z, h] with settings aimed at learning within a
# few hundred thousand steps on 2 CPU cores, one frame a decision, 1-step returns, acting with the mean action, no
# charge for skipped tiles. docs/experiments/sac.md gives what it measured.
algo: sac

timesteps: 200000
n_envs: 8
vec_env: subproc
learning_rate: 7.3e-4      # RL Baselines3 Zoo's SAC/TQC rate for continuous control
buffer_size: 300000
batch_size: 256
learning_starts: 5000
tau: 0.02                  # faster target updates, as the Zoo's
gamma: 0.99
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions (the CPU budget)
ent_coef: auto
use_sde: false

action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the policy's centre
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100, so that stopping is not a cheap way out

features_dim: 512          # the paper's 512 layer in front of actor and critics
pi_arch: [256, 256]
qf_arch: [256, 256]

eval_every: 25000
eval_episodes: 10
