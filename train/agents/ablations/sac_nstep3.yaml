# Ablation of sac_best (`--config ablations/sac_nstep3`): sac_repeat2 with 3-step returns, each critic target
# summing up to 3 decisions' rewards before it bootstraps, for 150,000 decisions. docs/experiments/sac.md gives
# what it measured.
algo: sac
base: sac_repeat2.yaml     # every other setting as there

n_steps: 3                 # n-step returns (SB3's NStepReplayBuffer), cut at an episode's end
timesteps: 150000          # decisions: 300,000 frames, about 43 minutes on 2 cores
