# DDPG on [z, h] with the settings that made SAC drive on 2 CPU cores (`sb3-wm train ddpg --config ddpg_best`):
# RL Baselines3 Zoo's rates and frame skip, 3-step returns, and the training-only charges for stopping and for
# skipped tiles. The algorithm stays DDPG (one critic, a deterministic actor, Ornstein-Uhlenbeck exploration);
# not in the paper, whose settings are ddpg.yaml. results/ holds what it scored.
algo: ddpg

timesteps: 150000          # decisions: 300,000 frames with action_repeat 2
action_repeat: 2           # part of the agent: selection, evaluate, play and collect repeat too
n_steps: 3                 # 3-step returns (SB3's NStepReplayBuffer), cut at an episode's end
n_envs: 8
vec_env: subproc
learning_rate: 7.3e-4      # RL Baselines3 Zoo's rate for continuous control (actor and critic)
buffer_size: 300000
batch_size: 256
learning_starts: 5000
tau: 0.02
gamma: 0.99
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions (the CPU budget)

stochastic_actor: false    # the stock DDPG actor: explores by its noise alone
noise_scale: 1.0           # OU noise, stationary std 0.37 at scale 1 ...
noise_decay: 0.97          # ... times 0.97 after each of an env's episodes (about 0.25 by the end) ...
noise_scale_min: 0.1       # ... down to 0.1

action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the actor's centre
no_progress_patience: 100  # training only: end an episode after 100 frames without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100, so that stopping is not a cheap way out
skipped_tile_penalty: 10.0 # training only: a charge per skipped tile ...
skipped_tile_charge: skip  # ... at the step that leaves it behind, paid back if the car visits it later

features_dim: 512          # the paper's 512 layer in front of actor and critic
pi_arch: [256, 256]
action_embed_dim: 512      # the paper's action layer in the critic ...
qf_arch: [256, 256]        # ... then 256, 256 -> Q

eval_every: 25000
eval_episodes: 10
