# SAC on [z, h] as sac_nstep3, acting by sampling from its policy instead of with its mean action
# (`sb3-wm train sac --config sac_sampled`): its checks, final selection, `evaluate` and `play` sample, seeded per
# episode; training is sac_nstep3's run. Not in the paper; docs/results.md gives what it measured: over three seeds
# 863.8, 845.9 and 815.4, a mean of 841.7 (the same winners with their mean action: 854.1, 808.9, 779.1).
algo: sac
base: sac_nstep3           # every other setting as there

deterministic: false       # act by sampling (chosen on the selection seeds); `evaluate --deterministic` overrides
