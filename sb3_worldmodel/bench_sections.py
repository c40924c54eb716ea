"""The sections of ``sb3-wm bench`` and what each measures, apart from :mod:`sb3_worldmodel.bench` so that
``sb3-wm bench --help`` lists them without importing torch."""

SECTION_HELP: dict[str, str] = {
    "env": "gymnasium's CarRacing-v3 against the fast env, steps/s on one core",
    "world-model": "the world-model wrapper's cost per env step at batch 1, 2 and 8; encode images/s",
    "collect": "rollout collection frames/s with 1 and 2 workers, bytes per frame on disk",
    "vae": "VAE training images/s through the data pipeline and on random tensors; peak memory",
    "dream": "dream steps/s against real env + world-model steps/s at the same batch",
    "train": "SB3 training steps/s against the env + world model alone; off-policy ms per gradient step",
    "cmaes": "CMA-ES env steps/s per core, one episode at a time and in lock-step batches",
}
