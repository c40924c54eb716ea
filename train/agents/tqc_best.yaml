# TQC (sb3-contrib) on [z, h] (`sb3-wm train tqc --config tqc_best`): SAC's settings of the CPU budget with
# distributional critics in place of SAC's twin Q-networks. Not in the paper; docs/experiments/tqc.md gives what
# it measured.
algo: tqc

timesteps: 200000
n_envs: 8
vec_env: subproc
learning_rate: 7.3e-4      # RL Baselines3 Zoo's SAC/TQC rate for continuous control
buffer_size: 300000
batch_size: 256
learning_starts: 5000
tau: 0.02
gamma: 0.99
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions (the CPU budget)
ent_coef: auto
use_sde: false

n_quantiles: 25            # sb3-contrib's defaults: 2 critics of 25 quantiles, the top 2 of each dropped
n_critics: 2
top_quantiles_to_drop_per_net: 2

action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the policy's centre
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100

features_dim: 512
pi_arch: [256, 256]
qf_arch: [256, 256]

eval_every: 25000
eval_episodes: 10
