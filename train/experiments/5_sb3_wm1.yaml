# Experiment 5: PPO and DDPG on World Model 1 features [z, h]. Table I WM1 column (DDPG 710 ± 206, PPO 739 ± 186).
experiment: 5
title: PPO and DDPG on WM1
world_model: wm1
agents: [ppo, ddpg]
