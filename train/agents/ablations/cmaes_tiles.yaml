# Ablation of cmaes_best (`--config ablations/cmaes_tiles`): cmaes_tuned plus a training-only charge of 30 per
# tile left behind unvisited at a training episode's end (a CarRacing-v3 lap ends only once every tile is
# visited); population 16. docs/experiments/cmaes-wm2.md gives what it measured.
algo: cmaes
base: cmaes_tuned.yaml     # every other setting as there

skipped_tile_penalty: 30.0 # training only: -30 per tile left unvisited behind the furthest one visited
