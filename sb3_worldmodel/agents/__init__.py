"""
Agents on world-model features or pixels: the agent folder and :func:`load_agent` (:mod:`.folder`), the registry
of algorithms (:mod:`.registry`), the CMA-ES linear controller (:mod:`.controller`, :mod:`.cmaes`), the SB3
algorithms with the paper's networks (:mod:`.algorithms`, :mod:`.policies`, :mod:`.sb3`), the pixel baselines
(:mod:`.pixels`), episodes on fixed seeds (:mod:`.episodes`) and ``sb3-wm train`` (:func:`train_agent`).
"""

from sb3_worldmodel.agents.algorithms import SB3_ALGORITHMS, DDPGConfig, PPOConfig, SB3Algorithm
from sb3_worldmodel.agents.cmaes import generation_seeds, train_cmaes
from sb3_worldmodel.agents.configs import AgentConfig, CMAESConfig, SB3AgentConfig
from sb3_worldmodel.agents.controller import LinearController, squash_actions
from sb3_worldmodel.agents.episodes import AgentSpec, EpisodeRunner, make_runner, run_episode
from sb3_worldmodel.agents.folder import (
    AGENT_FILE,
    EVAL_SEED,
    OBS_PIXELS,
    OBS_WORLD_MODEL,
    SEED_LIMIT,
    SELECTION_SEED,
    TRAIN_SEED_BASE,
    Agent,
    WorldModelChangedWarning,
    load_agent,
    read_agent_info,
    resolve_world_model,
)
from sb3_worldmodel.agents.pixels import GrayscaleFrame, PixelEncoderCNN, wrap_pixels
from sb3_worldmodel.agents.policies import (
    ActionEmbeddingCritic,
    DecayingOUNoise,
    GaussianActor,
    PaperDDPGPolicy,
    StepDecaySchedule,
    WorldModelExtractor,
)
from sb3_worldmodel.agents.registry import ALGOS, CONFIG_CLASSES, MODEL_FILES, TITLES, load_config, load_policy
from sb3_worldmodel.agents.sb3 import EpisodeCSVCallback, ModelSelectionCallback, build_model, make_training_env
from sb3_worldmodel.agents.train import train_agent

__all__ = [
    "AGENT_FILE",
    "ALGOS",
    "CONFIG_CLASSES",
    "EVAL_SEED",
    "MODEL_FILES",
    "OBS_PIXELS",
    "OBS_WORLD_MODEL",
    "SB3_ALGORITHMS",
    "SEED_LIMIT",
    "SELECTION_SEED",
    "TITLES",
    "TRAIN_SEED_BASE",
    "ActionEmbeddingCritic",
    "Agent",
    "AgentConfig",
    "AgentSpec",
    "CMAESConfig",
    "DDPGConfig",
    "DecayingOUNoise",
    "EpisodeCSVCallback",
    "EpisodeRunner",
    "GaussianActor",
    "GrayscaleFrame",
    "LinearController",
    "ModelSelectionCallback",
    "PPOConfig",
    "PaperDDPGPolicy",
    "PixelEncoderCNN",
    "SB3AgentConfig",
    "SB3Algorithm",
    "StepDecaySchedule",
    "WorldModelChangedWarning",
    "WorldModelExtractor",
    "build_model",
    "generation_seeds",
    "load_agent",
    "load_config",
    "load_policy",
    "make_runner",
    "make_training_env",
    "read_agent_info",
    "resolve_world_model",
    "run_episode",
    "squash_actions",
    "train_agent",
    "train_cmaes",
    "wrap_pixels",
]
