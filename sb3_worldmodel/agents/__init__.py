"""
Agents on world-model features or pixels: the agent folder and :func:`load_agent` (:mod:`.folder`), the registry
of algorithms (:mod:`.registry`), the CMA-ES linear controller (:mod:`.controller`, :mod:`.cmaes`), the SB3
algorithms with the paper's networks (:mod:`.algorithms`, :mod:`.policies`, :mod:`.sb3`), the pixel baselines
(:mod:`.pixels`), episodes on fixed seeds (:mod:`.episodes`) and ``sb3-wm train`` (:func:`train_agent`).
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.agents.algorithms": ["SB3_ALGORITHMS", "DDPGConfig", "PPOConfig", "SB3Algorithm"],
        "sb3_worldmodel.agents.cmaes": ["generation_seeds", "train_cmaes"],
        "sb3_worldmodel.agents.configs": ["AgentConfig", "CMAESConfig", "SB3AgentConfig"],
        "sb3_worldmodel.agents.controller": ["LinearController", "squash_actions"],
        "sb3_worldmodel.agents.episodes": ["AgentSpec", "EpisodeRunner", "make_runner", "run_episode"],
        "sb3_worldmodel.agents.folder": [
            "AGENT_FILE",
            "EVAL_SEED",
            "OBS_PIXELS",
            "OBS_WORLD_MODEL",
            "SEED_LIMIT",
            "SELECTION_SEED",
            "TEST_SEED",
            "TRAIN_SEED_BASE",
            "Agent",
            "WorldModelChangedWarning",
            "load_agent",
            "read_agent_info",
            "resolve_world_model",
        ],
        "sb3_worldmodel.agents.pixels": ["GrayscaleFrame", "PixelEncoderCNN", "wrap_pixels"],
        "sb3_worldmodel.agents.policies": [
            "ActionEmbeddingCritic",
            "DecayingOUNoise",
            "GaussianActor",
            "PaperDDPGPolicy",
            "StepDecaySchedule",
            "WorldModelExtractor",
        ],
        "sb3_worldmodel.agents.registry": [
            "ALGORITHMS",
            "ALGOS",
            "Algorithm",
            "load_config",
            "load_policy",
        ],
        "sb3_worldmodel.agents.sb3": [
            "EpisodeCSVCallback",
            "ModelSelectionCallback",
            "build_model",
            "make_training_env",
        ],
        "sb3_worldmodel.agents.train": ["train_agent"],
    },
)
