# full: the paper's scale (10,000 random rollouts for WM1; 1,000 + 1,000 for WM2; 250 CMA-ES generations,
# 500 DDPG and 250 PPO training rollouts of 1000 steps, 16 envs; 100 evaluation episodes). Days on a
# 2-core machine: run it on a many-core machine (see docs/reproducing.md).
experiments: [1, 2, 3, 4, 5, 6]
wm1_rollouts: 10000
wm2_random_rollouts: 1000
wm2_policy_rollouts: 1000
vae: {epochs: 10, batch_size: 100}
mdrnn: {epochs: 20}
agents:
  cmaes: {generations: 250, popsize: 16, trials: 1}
  ppo: {timesteps: 250000, n_envs: 16}
  ddpg: {timesteps: 500000, n_envs: 16}
eval_episodes: 100
runs: 3                    # each Table I cell over 3 training runs (sb3-wm study), scored on the test split
