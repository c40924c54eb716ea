# TQC (sb3-contrib) on [z, h] with sac_tuned's settings (`sb3-wm train tqc --config tqc_tuned`): the same
# envs, update rate, learning rate, action mapping and training-only no-progress cut, with TQC's distributional
# critics in place of SAC's twin Q-networks. Not in the paper; docs/results.md gives what it measured.
algo: tqc
base: sac_tuned            # every other setting as there (TQC has all of SAC's)

# Distributional critics (sb3-contrib's defaults): 2 critics of 25 quantiles, the top 2 of each dropped.
n_quantiles: 25
n_critics: 2
top_quantiles_to_drop_per_net: 2
