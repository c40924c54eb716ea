# CrossQ (sb3-contrib) on [z, h] (`sb3-wm train crossq --config crossq_best`): SAC's settings of the CPU budget
# (2 frames a decision, 3-step returns) without target critics, with batch renormalisation in actor and critics
# and Adam's beta1 at 0.5. Not in the paper; docs/experiments/crossq.md gives what it measured.
algo: crossq

timesteps: 150000          # decisions: 300,000 frames
n_envs: 8
learning_rate: 7.3e-4      # RL Baselines3 Zoo's SAC/TQC rate (sb3-contrib's CrossQ default: 1e-3)
learning_starts: 5000
train_freq: 1              # an update every step of the 8 envs ...
gradient_steps: 2          # ... of 2 gradient steps: one per 4 transitions, as SAC's
policy_delay: 1            # the actor updated at every gradient step, as SAC's: CrossQ's 3 comes with one gradient
                           # step per transition, and here would leave the actor a third of SAC's updates
n_steps: 3                 # 3-step returns
qf_arch: [256, 256]        # SAC's critics; CrossQ's wider default (1024, 1024) costs more per step
action_repeat: 2           # each action held for 2 frames
action_map: clip_brake     # [-1, 1]^3 with brake = clip(a, 0, 1): no brake at the policy's centre
no_progress_patience: 100  # training only: end an episode after 100 steps without a new tile ...
no_progress_penalty: 100.0 # ... with a penalty of 100
eval_every: 25000
