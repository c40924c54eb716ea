# Ablation of cmaes_best (`--config ablations/cmaes_tuned`): CMA-ES with the paper's population of 16, each
# candidate scored on 2 tracks, full-length training episodes that end after 100 steps without a new tile; no
# charge for skipped tiles. docs/experiments/cmaes-wm2.md gives what it measured.
algo: cmaes

generations: 40
popsize: 16
trials: 2                  # 2 tracks per candidate (the paper: 1; Ha & Schmidhuber: 16)
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile; model
                           # selection and evaluation play CarRacing's own 1000 steps
max_episode_steps: null
eval_every: 10
eval_episodes: 10
batch_episodes: 8
