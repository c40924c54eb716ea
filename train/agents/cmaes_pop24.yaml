# cmaes_tiles with pycma's own population for the controller's 867 weights, 4 + int(3 ln 867) = 24 candidates
# a generation instead of 16 (`sb3-wm train cmaes --config cmaes_pop24`). 40 generations of 24 x 2 tracks stay
# within the 2 million env frames of the solve issue on a WM2. docs/results.md lists what each seed scored.
algo: cmaes

generations: 40
popsize: 24                # pycma's default for 867 parameters (cmaes_tiles: 16; Ha & Schmidhuber: 64)
trials: 2                  # 2 tracks per candidate (the paper: 1; Ha & Schmidhuber: 16)
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile
skipped_tile_penalty: 30.0 # training only: -30 per tile left unvisited behind the furthest one visited
max_episode_steps: null
eval_every: 10
eval_episodes: 10
batch_episodes: 8
