# CMA-ES on the linear controller a = W [z, h] + b (`sb3-wm train cmaes --wm FILE`): 867 parameters for the
# 288-d observation and 3 actions; steering = tanh, gas = (tanh + 1) / 2, brake = clip(tanh, 0, 1) (World Models').
# These are also the defaults of sb3_worldmodel.agents.CMAESConfig.
# Use: sb3-wm train cmaes --wm runs/x/world_model.pt --out runs/x/cmaes --config train/agents/cmaes.yaml
algo: cmaes

generations: 250           # Fig. 4 of the paper: 250 generations (Ha & Schmidhuber: ~1800)
popsize: 16                # "population size of 16 instead of 64" (to match the 16 parallel agents of DDPG/PPO)
trials: 1                  # episodes per candidate, fitness = mean return (Ha & Schmidhuber: 16); all candidates
                           # of a generation play the same tracks, seeded from (run seed, generation)
sigma0: 0.1                # initial step size; the ES starts from W = 0, b = 0
workers: null              # worker processes scoring candidates (null: one per core, at most one per batch)
batch_episodes: 8          # episodes a worker plays in lock-step, one batched world-model call per step
                           # (1: one at a time); results depend on it, never on the workers

eval_every: 10             # model selection: every 10 generations the distribution mean plays ...
eval_episodes: 10          # ... 10 fixed test episodes (seeds 900000 .. 900009); the best is best_model.npz
max_episode_steps: null    # null: CarRacing's 1000 steps
fast_env: true             # the fast pixel-identical CarRacing-v3 (false = --stock-env)
squash: clip_brake         # brake = clip(tanh, 0, 1) as in World Models' carracing/model.py; "affine": brake =
                           # (tanh + 1) / 2, which brakes at 0.5 at W = 0 (measured: docs/results.md)
