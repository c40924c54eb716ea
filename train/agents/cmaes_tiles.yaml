# cmaes_tuned plus a training-only charge for skipped tiles (`sb3-wm train cmaes --config cmaes_tiles`).
# A CarRacing-v3 lap ends only once every tile is visited, so a controller that cuts past a tile never finishes
# its lap; skipped_tile_penalty charges 30 per tile left behind unvisited at a training episode's end. Model
# selection and evaluation play CarRacing's own episodes. docs/results.md lists what each seed scored on a WM2.
algo: cmaes
base: cmaes_tuned          # every other setting as there

skipped_tile_penalty: 30.0 # training only: -30 per tile left unvisited behind the furthest one visited
