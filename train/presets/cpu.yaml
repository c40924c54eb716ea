# cpu: the most that 2 CPU cores reach in about 90 minutes, all six experiments. Sized by measurement on a
# 2-core machine (docs/performance.md): env steps (~1,000/s on 2 cores with the world model), VAE training
# (~800 images/s) and the 100-episode evaluations of nine agents (~15 min) set the budget. Deviations from
# the paper's settings made for the budget are marked "cpu:".
experiments: [1, 2, 3, 4, 5, 6]
wm1_rollouts: 200             # cpu: the paper uses 10,000
wm2_random_rollouts: 40       # cpu: 1,000
wm2_policy_rollouts: 40       # cpu: 1,000
rollout_max_steps: 500        # cpu: 1000; the second half of a random rollout is mostly grass
vae: {epochs: 3, max_frames: 40000, lr: 5.0e-4}  # cpu: 10 epochs of 10M frames at lr 1e-4 in the paper; far
                                                 # fewer updates here, so a higher lr
mdrnn: {epochs: 20}
agents:
  cmaes: {generations: 50, popsize: 16, trials: 1, max_episode_steps: 500, eval_every: 10, eval_episodes: 5}
  # cpu: PPO on [z, h] with `ppo_best`'s settings (not the paper's) on a 100,000-step schedule: the paper's
  # 250,000 steps take about 2 hours on 2 cores, while `ppo_best` drove on its best seeds from 100,000
  # (docs/results.md). DDPG does not drive in any budget that fits here (one gradient step ~50 ms): it keeps
  # 20,000 steps, with 4 envs and 2 gradient steps per 4 env steps.
  ppo: {config: ppo_best, timesteps: 100000}
  ddpg: {timesteps: 20000, n_envs: 4, gradient_steps: 2, learning_starts: 1000, eval_every: 10000, eval_episodes: 3}
baseline_agents:
  # cpu: PPO on pixels keeps the paper's settings at 20,000 steps, with 4 envs and bigger batches than the
  # paper's 16 envs / batch 5, so that the CNN's gradient steps fit the budget.
  ppo: {config: ppo, timesteps: 20000, n_envs: 4, n_steps: 128, batch_size: 64, eval_every: 10000, eval_episodes: 3}
eval_episodes: 100
