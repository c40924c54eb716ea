# Ablation of sac_best (`--config ablations/sac_sampled`): sac_nstep3 acting by sampling from its policy instead
# of with its mean action (checks, final selection, `evaluate` and `play` sample, seeded per episode); no charge
# for skipped tiles. docs/experiments/sac.md gives what it measured.
algo: sac
base: sac_nstep3.yaml      # every other setting as there

deterministic: false       # act by sampling (chosen on the selection seeds); `evaluate --deterministic` overrides
