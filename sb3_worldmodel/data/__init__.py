"""
Data: the rollout format and its manifest (:mod:`.rollouts`), collection (:mod:`.collect`), the streaming
datasets the VAE and the MDN-RNN train on (:mod:`.datasets`) and the frame preprocessing (:mod:`.preprocessing`).
"""

from sb3_worldmodel.data.collect import (
    BrownianPolicy,
    CollectConfig,
    CollectSummary,
    FrameRecorder,
    collect_rollouts,
)
from sb3_worldmodel.data.datasets import FrameDataset, SequenceDataset, load_series, save_series, sequence_starts
from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.data.rollouts import (
    BROWNIAN_SIGMA,
    CorruptRolloutError,
    CorruptRolloutWarning,
    Rollout,
    RolloutRef,
    RolloutWorkerError,
    SkipLog,
    open_rollout_dirs,
    read_manifest,
    read_meta,
    rollout_name,
    split_rollouts,
)

__all__ = [
    "BROWNIAN_SIGMA",
    "BrownianPolicy",
    "CollectConfig",
    "CollectSummary",
    "CorruptRolloutError",
    "CorruptRolloutWarning",
    "FrameDataset",
    "FrameRecorder",
    "Preprocessing",
    "Rollout",
    "RolloutRef",
    "RolloutWorkerError",
    "SequenceDataset",
    "SkipLog",
    "collect_rollouts",
    "load_series",
    "open_rollout_dirs",
    "read_manifest",
    "read_meta",
    "rollout_name",
    "save_series",
    "sequence_starts",
    "split_rollouts",
]
