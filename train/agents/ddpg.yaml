# DDPG on world-model observations [z, h] (`sb3-wm train ddpg --wm FILE`) or on pixels (`--pixels`):
# the paper's settings mapped onto stable_baselines3.DDPG with sb3_worldmodel.agents.PaperDDPGPolicy.
# These are also the defaults of sb3_worldmodel.agents.DDPGConfig.
# Use: sb3-wm train ddpg --wm runs/x/world_model.pt --out runs/x/ddpg --config train/agents/ddpg.yaml
algo: ddpg

timesteps: 500000          # "DDPG agents trained for 500 rollouts" (episodes of 1000 steps)
n_envs: 16                 # "16 agents acting in 16 different environments" -> make_vec_env(n_envs=16)
vec_env: subproc           # raw-frame envs in their own processes; VecWorldModel encodes them in one batch
learning_rate: 1.0e-4      # "learning rate of 0.0001" (actor and critic)
buffer_size: 100000        # "experience replay buffer of max length 100000"
batch_size: 32             # "sampled in batches of 32 for each gradient step"
train_freq: 1              # an update after every step of the 16 envs ...
gradient_steps: -1         # ... with one gradient step per transition collected (16): each of the paper's
                           # 16 asynchronous agents takes its own gradient steps
learning_starts: 1000      # not in the paper: random actions for the first 1000 steps
tau: 0.005                 # not in the paper: SB3's soft target update
gamma: 0.99                # not in the paper: SB3's default
fused_adam: true           # not in the paper: torch's fused Adam kernel, the same update, faster

# Exploration: "a Brownian noise process ... scale reduced from 1.0 to a minimum of 0.1 at a decay rate of 0.99
# after each episode" -> DecayingOUNoise as action_noise (one per env, each decaying with its own episodes).
noise_scale: 1.0
noise_scale_min: 0.1
noise_decay: 0.99
noise_sigma: 0.2           # not in the paper: OU sigma at scale 1 (the DDPG paper's 0.2) ...
noise_theta: 0.15          # ... and mean reversion 0.15, with a time step of one env step:
noise_dt: 1.0              # stationary std 0.37 at scale 1, 0.04 at scale 0.1 (actions in [-1, 1] before rescaling)

# Networks: PaperDDPGPolicy (a TD3Policy subclass; DDPG = one critic, no target noise, no policy delay).
features_dim: 512          # "single layer of size 512": Linear(288 -> 512) + ReLU, or the CNN -> 512 (pixels)
pi_arch: [256, 256]        # actor: 256, 256 (ReLU) -> mu and sigma (3 each)  -> GaussianActor
stochastic_actor: true     # "a_t = mu + eps sigma, eps ~ N(0, I)": the actor acts with tanh(mu + eps sigma) and its
                           # loss differentiates through the sample; deterministic evaluation uses tanh(mu)
action_embed_dim: 512      # "take an input action and pass it to a layer of size 512 before concatenating it
                           # with the state" -> ActionEmbeddingCritic
qf_arch: [1024, 1024]      # critic after the concatenation: 1024, 1024 (ReLU) -> Q
save_replay_buffer: false  # true: checkpoints also save the replay buffer (a resumed run keeps its experience)

# Pixel baselines (--pixels only): 64x64 grayscale, 2 stacked frames.
image_size: 64
frame_stack: 2

# Model selection (the best of checks on 10 fixed test episodes is kept as best_model.zip).
eval_every: 20000          # timesteps between checks (not in the paper)
eval_episodes: 10          # "10 test rollouts", on the fixed seeds 900000 .. 900009
eval_workers: 0            # 0: checks run in the training process; N: in N worker processes
final_selection_episodes: 0 # N: the best checks replay N more selection episodes at the end ...
final_selection_top: 3      # ... these 3; the best over all its episodes becomes best_model.zip
max_episode_steps: null    # null: CarRacing's 1000 steps
fast_env: true             # the fast pixel-identical CarRacing-v3 (false = --stock-env)
