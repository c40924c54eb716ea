"""
Where the work of many episodes runs: worker processes on this machine, or Ray actors on a cluster.

:mod:`~sb3_worldmodel.parallel.ray` is the only module of the package that imports Ray (an optional extra);
the rest of the package asks for it only when ``BackendConfig.name == "ray"``.
"""

from sb3_worldmodel.parallel.backend import (
    BACKENDS,
    DEFAULT_TASK_TIMEOUT,
    BackendConfig,
    available_cpus,
    default_workers,
)

__all__ = ["BACKENDS", "DEFAULT_TASK_TIMEOUT", "BackendConfig", "available_cpus", "default_workers"]
