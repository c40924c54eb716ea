# PPO on [z, h] with settings that suit SB3 rather than the paper's (`sb3-wm train ppo --config ppo_best`),
# from RL Baselines3 Zoo's CarRacing PPO (gSDE, long rollouts, 10 epochs, linear learning rate) on 8 envs. Not in
# the paper, whose settings are ppo.yaml; results/ holds what it scored and docs/experiments/ppo.md how each
# setting was chosen.
algo: ppo

timesteps: 300000          # the learning rate falls linearly to 0 here
n_envs: 8
n_steps: 512               # rollout 512 x 8 = 4096 steps per update (the paper: 20 x 16)
batch_size: 128
n_epochs: 10
learning_rate: 3.0e-4
lr_schedule: linear        # 3e-4 -> 0 over the run
gamma: 0.99
gae_lambda: 0.95
ent_coef: 0.0
clip_range: 0.2            # constant: decay 1.0
clip_range_min: 0.2
clip_range_decay: 1.0
vf_coef: 0.5
max_grad_norm: 0.5

use_sde: true              # gSDE: exploration noise that depends on the state, smooth within a rollout
sde_sample_freq: 4         # new exploration matrix every 4 steps
log_std_init: -3.0         # gSDE's small initial noise (std 0.05)
squash_output: false       # no tanh on the mean action

normalize_reward: false    # no VecNormalize on the rewards
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100 on its last step, so that stopping is not a cheap way out

features_dim: 512          # the paper's 512 layer in front of both heads
pi_arch: [256]
vf_arch: [256]
share_features_extractor: false

eval_every: 50000
eval_episodes: 10
