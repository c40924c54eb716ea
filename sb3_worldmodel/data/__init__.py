"""
Data: the rollout format and its manifest (:mod:`.rollouts`), collection (:mod:`.collect`), the streaming
datasets the VAE and the MDN-RNN train on (:mod:`.datasets`) and the frame preprocessing (:mod:`.preprocessing`).
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.data.collect": [
            "BrownianPolicy",
            "CollectConfig",
            "CollectSummary",
            "FrameRecorder",
            "collect_rollouts",
        ],
        "sb3_worldmodel.data.datasets": [
            "FrameDataset",
            "SequenceDataset",
            "load_series",
            "save_series",
            "sequence_starts",
        ],
        "sb3_worldmodel.data.preprocessing": ["Preprocessing"],
        "sb3_worldmodel.data.rollouts": [
            "BROWNIAN_SIGMA",
            "CorruptRolloutError",
            "CorruptRolloutWarning",
            "Rollout",
            "RolloutRef",
            "RolloutWorkerError",
            "SkipLog",
            "open_rollout_dirs",
            "read_manifest",
            "read_meta",
            "rollout_name",
            "split_rollouts",
        ],
    },
)
