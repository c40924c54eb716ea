"""
Where the work of many episodes runs: worker processes on this machine, or Ray actors on a cluster.

:mod:`~sb3_worldmodel.parallel.ray` is the only module of the package that imports Ray (an optional extra);
the rest of the package asks for it only when ``BackendConfig.name == "ray"``.
"""

from sb3_worldmodel._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "sb3_worldmodel.parallel.backend": [
            "BACKENDS",
            "DEFAULT_TASK_TIMEOUT",
            "BackendConfig",
            "available_cpus",
            "default_workers",
        ],
    },
)
