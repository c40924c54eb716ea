"""
``sb3-wm pipeline``: Experiments 1-6 end to end from a preset (:mod:`.config`), one resumable stage at a time
(:mod:`.stages`), then ``report.md`` with Table I and the figures (:mod:`.report`).
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.pipeline.config": ["PRESETS", "PipelineConfig", "load_pipeline_config", "read_experiments"],
        "sb3_worldmodel.pipeline.report": ["write_report"],
        "sb3_worldmodel.pipeline.stages": ["Pipeline", "run_pipeline"],
    },
)
