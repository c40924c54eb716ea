# Experiment 3: iteration 2. World Model 2 is retrained on random rollouts plus rollouts of the
# Experiment 2 controller, then a new CMA-ES controller is trained on it. Table I, CMA-ES / WM2 (825 ± 150).
experiment: 3
title: CMA-ES on WM2
world_model: wm2
agents: [cmaes]
