# Ablation of sac_best (`--config ablations/sac_repeat2`): sac_tuned with each action held for 2 frames (RL
# Baselines3 Zoo's frame skip for CarRacing). docs/experiments/sac.md gives what it measured.
algo: sac
base: sac_tuned.yaml       # every other setting as there

timesteps: 100000          # decisions (SB3's steps): 200,000 frames
action_repeat: 2           # part of the agent: selection, evaluate, play and collect repeat too
# With 2 frames a decision, gamma 0.99 is about 0.995 per frame; no_progress_patience (100 frames) is 50
# decisions and eval_every counts decisions. target_entropy stays SB3's auto (-3).
