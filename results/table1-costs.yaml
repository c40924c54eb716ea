# What one run of each Table I cell not yet run takes on this project's machine (2 cores, AMD EPYC), and what the
# figure rests on. `sb3-wm results` shows it in the cell until a study fills it.
cmaes:
  baseline: &cmaes
    hours: 1.4 to 1.7
    basis: >-
      the paper's 250 generations of 16 candidates x 1 episode of 1,000 frames (4.0 million frames, plus 250,000
      for 25 selection checks of 10 episodes) at 354 to 424 env steps/s per core in lock-step, on 2 cores
      (docs/performance.md, CMA-ES generations in lock-step)
  WM1: *cmaes
  WM2: *cmaes
ppo:
  WM1:
    hours: 2.4
    basis: >-
      the PPO / WM2 cell, the same settings and networks on a world model of the same sizes: 2 h 22 min
      (results/table1-ppo-paper-wm2.json)
ddpg:
  WM1: &ddpg
    hours: 3.5 to 17
    basis: >-
      500,000 env steps with one gradient step of batch 32 per transition: 19.6 ms a gradient step and 330 env
      steps/s on an idle day (docs/performance.md, Off-policy gradient steps at batch 32 and 256), up to the
      rates of busier days there (Fused Adam), on 2 cores
  WM2: *ddpg
