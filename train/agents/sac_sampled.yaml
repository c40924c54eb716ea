# SAC on [z, h] as sac_nstep3, acting by sampling from its policy instead of with its mean action
# (`sb3-wm train sac --config sac_sampled`): its checks, final selection, `evaluate` and `play` sample, seeded per
# episode; training is sac_nstep3's run. Not in the paper; docs/experiments/sac.md gives what it
# measured.
algo: sac
base: sac_nstep3           # every other setting as there

deterministic: false       # act by sampling (chosen on the selection seeds); `evaluate --deterministic` overrides
