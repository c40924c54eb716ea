# quick: the README's main job (<= 15 minutes on 2 cores). A real world model from 60 short random rollouts,
# a CMA-ES controller trained on it and one on an untrained world model (Experiments 1 and 2), both scored
# on 20 full-length episodes. For Table I at scale see the `cpu` and `full` presets.
experiments: [1, 2]
wm1_rollouts: 60
rollout_max_steps: 300
vae: {epochs: 4, batch_size: 100}
mdrnn: {epochs: 10}
agents:
  cmaes: {generations: 12, popsize: 8, eval_every: 4, eval_episodes: 4, max_episode_steps: 400}
eval_episodes: 20
