# quick: the README's main job (<= 15 minutes and <= 30 CPU-minutes on 2 cores). A real world model from 60
# short random rollouts and a CMA-ES controller trained on it (Experiment 2), scored on 20 full-length episodes,
# then a video of its first evaluation episode. Experiment 1 (CMA-ES on an untrained world model) is left out: a
# second CMA-ES run of this size would double the budget; add it with --experiments 1,2. For Table I at scale see
# the `cpu` and `full` presets.
experiments: [2]
wm1_rollouts: 60
rollout_max_steps: 300
vae: {epochs: 4, batch_size: 100}
mdrnn: {epochs: 10}
agents:
  # World Models' squashing (the default; brake = clip(tanh, 0, 1), off at W = 0), 25 generations of 16 on
  # 500-step training episodes, model selection every 5 generations on 4 episodes
  cmaes: {generations: 25, popsize: 16, trials: 1, eval_every: 5, eval_episodes: 4, max_episode_steps: 500}
eval_episodes: 20
