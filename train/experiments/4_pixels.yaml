# Experiment 4: PPO and DDPG on pixels: 64x64 grayscale, 2 stacked frames, the VAE encoder's conv layers
# -> 512, the same heads as on world-model features. Table I baseline column (DDPG 845 ± 167, PPO 153 ± 137).
experiment: 4
title: PPO and DDPG on pixels
world_model: pixels
agents: [ppo, ddpg]
