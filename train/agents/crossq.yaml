# CrossQ (sb3-contrib) on world-model observations [z, h] (`sb3-wm train crossq --wm FILE`) or on pixels (`--pixels`):
# not in the paper. sb3_contrib.CrossQ with its defaults, behind the paper's 512 features layer: SAC without target
# critics, with batch renormalisation in actor and critics. These are also the defaults of
# sb3_worldmodel.agents.algorithms.CrossQConfig.
# Use: sb3-wm train crossq --wm runs/x/world_model.pt --out runs/x/crossq --config train/agents/crossq.yaml
algo: crossq

timesteps: 500000          # DDPG's budget in the paper (500 episodes of 1000 steps)
n_envs: 16                 # as the paper's 16 parallel agents; one gradient step per update (train_freq x n_envs
vec_env: subproc           # transitions), so the update-to-data ratio is 1/16 unless gradient_steps is raised
learning_rate: 1.0e-3      # sb3-contrib's CrossQ default (actor, critics, entropy coefficient)
adam_beta1: 0.5            # CrossQ's authors' Adam (torch's default: 0.9)
buffer_size: 300000        # ~0.7 GB of [z, h] transitions
batch_size: 256            # SB3's default; each critic update runs 2 x 256 (current and next transitions)
learning_starts: 5000      # random actions first
gamma: 0.99
train_freq: 1
gradient_steps: 1          # -1: one gradient step per transition collected
policy_delay: 3            # an actor update every 3 critic updates
ent_coef: auto             # learnt entropy coefficient (target entropy -3); "auto_0.1" or a number also work
use_sde: false             # gSDE exploration
sde_sample_freq: -1

# Networks: Linear(288 -> 512) + ReLU (or the CNN -> 512 on pixels) in front of sb3-contrib's CrossQ heads.
features_dim: 512
pi_arch: [256, 256]        # actor: 256, 256 -> squashed Gaussian
qf_arch: [1024, 1024]      # each of the 2 critics: wide, as CrossQ's authors advise
batch_norm_momentum: 0.01  # running statistics' rate
renorm_warmup_steps: 100000  # gradient steps from plain batch norm to batch renormalisation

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
