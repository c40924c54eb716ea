# TQC (sb3-contrib) on world-model observations [z, h] (`sb3-wm train tqc --wm FILE`) or on pixels (`--pixels`): not in the
# paper. sb3_contrib.TQC with its defaults, behind the paper's 512 features layer. These are also the
# defaults of sb3_worldmodel.agents.algorithms.TQCConfig.
# Use: sb3-wm train tqc --wm runs/x/world_model.pt --out runs/x/tqc --config train/agents/tqc.yaml
algo: tqc

timesteps: 500000          # DDPG's budget in the paper (500 episodes of 1000 steps)
n_envs: 16                 # as the paper's 16 parallel agents; one gradient step per update (train_freq x n_envs
vec_env: subproc           # transitions), so the update-to-data ratio is 1/16 unless gradient_steps is raised
learning_rate: 3.0e-4      # SB3's default (actor, critics, entropy coefficient)
buffer_size: 300000        # ~0.7 GB of [z, h] transitions
batch_size: 256            # SB3's default
learning_starts: 5000      # random actions first
tau: 0.005
gamma: 0.99
train_freq: 1
gradient_steps: 1          # -1: one gradient step per transition collected
ent_coef: auto             # learnt entropy coefficient (target entropy -3); "auto_0.1" or a number also work
use_sde: false             # gSDE exploration
sde_sample_freq: -1

# Networks: Linear(288 -> 512) + ReLU (or the CNN -> 512 on pixels) in front of SB3's heads.
features_dim: 512
pi_arch: [256, 256]        # actor: 256, 256 -> squashed Gaussian
qf_arch: [256, 256]        # each of the 2 critics

# Pixel baselines (--pixels only): 64x64 grayscale, 2 stacked frames.
image_size: 64
frame_stack: 2

# Model selection and environment.
eval_every: 20000
eval_episodes: 10
eval_workers: 0
final_selection_episodes: 0
final_selection_top: 3
max_episode_steps: null
fast_env: true

# Distributional critics (sb3-contrib's defaults): 2 critics of 25 quantiles, the top 2 of each dropped.
n_quantiles: 25
n_critics: 2
top_quantiles_to_drop_per_net: 2
