# Experiment 2: World Model 1 (VAE + MDRNN trained on random Brownian rollouts) + CMA-ES controller.
# Table I, CMA-ES / WM1 (paper: 632 ± 184).
experiment: 2
title: CMA-ES on WM1
world_model: wm1
agents: [cmaes]
