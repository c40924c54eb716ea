"""
``sb3-wm pipeline``: Experiments 1-6 end to end from a preset (:mod:`.config`), one resumable stage at a time
(:mod:`.stages`), then ``report.md`` with Table I and the figures (:mod:`.report`).
"""

from sb3_worldmodel.pipeline.config import PRESETS, PipelineConfig, load_pipeline_config, read_experiments
from sb3_worldmodel.pipeline.report import write_report
from sb3_worldmodel.pipeline.stages import Pipeline, run_pipeline

__all__ = [
    "PRESETS",
    "Pipeline",
    "PipelineConfig",
    "load_pipeline_config",
    "read_experiments",
    "run_pipeline",
    "write_report",
]
