# Experiment 1: CMA-ES linear controller on an untrained (randomly initialised) VAE and MDRNN.
# The paper's CMA-ES baseline column of Table I (-46 ± 13): world-model features with no learning.
experiment: 1
title: CMA-ES on an untrained world model
world_model: untrained   # untrained | wm1 | wm2 | pixels
agents: [cmaes]
