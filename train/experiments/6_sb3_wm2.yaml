# Experiment 6: PPO and DDPG on World Model 2 features [z, h]. Table I WM2 column (DDPG 842 ± 78, PPO 812 ± 158).
experiment: 6
title: PPO and DDPG on WM2
world_model: wm2
agents: [ppo, ddpg]
