# smoke: every stage of every experiment on toy sizes, for the tests (<= 3 minutes on 2 cores).
# Its numbers mean nothing; it proves the plumbing.
experiments: [1, 2, 3, 4, 5, 6]
workers: 1                 # one worker process per pool: the pools' plumbing at half the CPU (tests/test_evaluate.py
                           # and tests/test_data.py check that 2 workers give the same results)
wm1_rollouts: 3
wm2_random_rollouts: 2
wm2_policy_rollouts: 2
rollout_max_steps: 40
policy_rollout_max_steps: 50
vae: {epochs: 1, batch_size: 16, val_fraction: 0.34, tensorboard: false}
mdrnn: {epochs: 1, seq_len: 8, batch_size: 4, val_fraction: 0.34, tensorboard: false}
agents:
  cmaes: {generations: 2, popsize: 4, eval_every: 1, eval_episodes: 1, max_episode_steps: 30, workers: 0}
  ppo: {timesteps: 64, n_envs: 2, vec_env: dummy, n_steps: 16, batch_size: 8, n_epochs: 1,
        eval_every: 64, eval_episodes: 1, max_episode_steps: 30}
  ddpg: {timesteps: 64, n_envs: 2, vec_env: dummy, learning_starts: 16, batch_size: 8, buffer_size: 1000,
         gradient_steps: 1, eval_every: 64, eval_episodes: 1, max_episode_steps: 30}
wm2_agents:
  cmaes: {trials: 2}
eval_episodes: 2
eval_max_episode_steps: 30
