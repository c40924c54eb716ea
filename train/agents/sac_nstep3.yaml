# SAC on [z, h] as sac_repeat2 with 3-step returns (`sb3-wm train sac --config sac_nstep3`): each critic target sums
# up to 3 decisions' rewards before it bootstraps. Not in the paper; docs/results.md gives what it measured: over
# three seeds 820.4, 808.9 and 749.9, a mean of 793.1 against sac_repeat2's 740.1 (634.7, 893.9, 691.7).
algo: sac
base: sac_repeat2          # every other setting as there

n_steps: 3                 # n-step returns (SB3's NStepReplayBuffer), cut at an episode's end
