# CMA-ES on the linear controller a = W [z, h] + b, tuned to drive on a WM2 within about 2 million env frames
# (`sb3-wm train cmaes --config cmaes_best`). Not in the paper, whose settings are cmaes.yaml; results/ holds what
# it scored and docs/experiments/cmaes-wm2.md how each setting was chosen.
algo: cmaes

generations: 40
popsize: 24                # pycma's own population for 867 weights, 4 + int(3 ln 867) (the paper: 16)
trials: 2                  # 2 tracks per candidate (the paper: 1; Ha & Schmidhuber: 16)
batch_episodes: 8          # episodes a worker plays in lock-step
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile
skipped_tile_penalty: 30.0 # training only: -30 per tile left behind unvisited, at the episode's end (a lap ends
                           # only once every tile is visited, so a cut corner costs the rest of the episode)
max_episode_steps: null    # CarRacing's own 1000 steps
eval_every: 10             # generations between model-selection checks
eval_episodes: 10
