# PPO on world-model observations [z, h] (`sb3-wm train ppo --wm FILE`) or on pixels (`--pixels`):
# the paper's settings mapped onto stable_baselines3.PPO. These are also the defaults of
# sb3_worldmodel.agents.PPOConfig; this file documents the mapping and is a template for variants.
# Use: sb3-wm train ppo --wm runs/x/world_model.pt --out runs/x/ppo --config train/agents/ppo.yaml
algo: ppo

timesteps: 250000          # "PPO agents trained for 250 rollouts" (CarRacing episodes of 1000 steps)
n_envs: 16                 # "16 agents acting in 16 different environments" -> make_vec_env(n_envs=16)
vec_env: subproc           # raw-frame envs in their own processes; VecWorldModel encodes them in one batch
learning_rate: 1.0e-4      # "learning rate of 0.0001" -> PPO(learning_rate)
n_steps: 20                # "gradient updates are taken every 20 time-steps" -> n_steps per env (rollout 20 x 16 = 320)
batch_size: 5              # "batch size of 5" -> minibatch size (SB3 needs >= 2; 320 / 5 = 64 minibatches per epoch)
n_epochs: 4                # "over 4 epochs"
ent_coef: 0.005            # "entropy prioritization weight of 0.005"
clip_range: 0.1            # "clip ratio decayed from 0.1 ..."
clip_range_min: 0.01       # "... to a minimum of 0.01 ..."
clip_range_decay: 0.995    # "... at a decay rate of 0.995 after each batch update" -> StepDecaySchedule as clip_range
gamma: 0.99                # not in the paper: SB3's default
gae_lambda: 0.95           # not in the paper: SB3's default
vf_coef: 0.5               # not in the paper: SB3's default
max_grad_norm: 0.5         # not in the paper: SB3's default
fused_adam: true           # not in the paper: torch's fused Adam kernel, the same update, faster

# Networks: policy_kwargs of SB3's ActorCriticPolicy.
features_dim: 512          # "single layer of size 512" (ReLU): WorldModelExtractor = Linear(288 -> 512) + ReLU;
                           # pixels: PixelEncoderCNN = the VAE encoder's 4 convs -> Linear -> 512 + ReLU
pi_arch: [256, 256]        # actor: 256, 256 (ReLU) -> mu (3)            -> net_arch["pi"], activation_fn=nn.ReLU
vf_arch: [1024, 1024]      # critic: 1024, 1024 (ReLU) -> V (1)           -> net_arch["vf"]
share_features_extractor: false  # actor and critic each have their own 512 layer (the paper's two networks)
log_std_init: 0.0
# Deviation: the paper's actor outputs sigma from the state (two heads of size 3, mu and sigma); SB3's PPO
# learns a state-independent log sigma per action (DiagGaussianDistribution), initialised to log_std_init.
# SB3 also clips sampled actions to the action space instead of squashing them.

# Pixel baselines (--pixels only): 64x64 grayscale (the world model's resize, then RGB -> gray), 2 stacked frames.
image_size: 64
frame_stack: 2

# Model selection ("the model saved at the point where it achieved the highest score over 10 test rollouts").
eval_every: 20000          # timesteps between checks (not in the paper)
eval_episodes: 10          # "10 test rollouts", on the fixed seeds 900000 .. 900009
eval_workers: 0            # 0: checks run in the training process; N: in N worker processes
final_selection_episodes: 0 # N: the best checks replay N more selection episodes at the end ...
final_selection_top: 3      # ... these 3; the best over all its episodes becomes best_model.zip
max_episode_steps: null    # null: CarRacing's 1000 steps
fast_env: true             # the fast pixel-identical CarRacing-v3 (false = --stock-env)
