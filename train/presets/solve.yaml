# solve: aimed at CarRacing's "solved" line (900 over 100 episodes) within 2 million env frames (collection,
# CMA-ES training episodes and model selection; the final evaluations excluded). Experiments 2 and 3: a small
# WM1 from short random rollouts, its CMA-ES controller, then WM2 trained mostly on that controller's
# full-length rollouts and a second CMA-ES controller on it with `cmaes_best`'s settings: 24 candidates a
# generation, each scored on 2 tracks with training episodes that end after 100 steps without a new tile and a
# charge for each tile left behind. The env-frame budget, not the time, sets its size: 1.59 million frames in
# its run (docs/results.md has the measured frames and wall time). More cores shorten it up to 12 CMA-ES workers
# (48 episodes a generation in batches of 4); `--backend ray` spreads them over a cluster.
experiments: [2, 3]
wm1_rollouts: 60
rollout_max_steps: 300        # random rollouts: the second half of a long one is mostly grass
wm2_random_rollouts: 60
wm2_policy_rollouts: 80
policy_rollout_max_steps: 1000
vae: {epochs: 4, batch_size: 100, max_frames: 60000, lr: 5.0e-4}
mdrnn: {epochs: 20}
agents:
  # the WM1 controller only has to drive well enough to collect WM2's data
  cmaes: {generations: 25, popsize: 16, trials: 1, max_episode_steps: 500, eval_every: 5, eval_episodes: 4,
          batch_episodes: 4}
wm2_agents:
  # cmaes_best, 4 episodes per lock-step batch instead of its 8 (more batches keep 12 workers busy; the returns
  # depend on the batch size, so it stays as the preset's run measured it)
  cmaes: {config: cmaes_best, batch_episodes: 4}
eval_episodes: 100
