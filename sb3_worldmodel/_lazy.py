"""
Package namespaces that import a name's module when the name is first used (PEP 562), so that importing the
package, or a light module inside it, does not import torch, Stable-Baselines3 and Box2D: ``sb3-wm --help``
reads every config's defaults without them.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable


def lazy_exports(
    package: str, modules: dict[str, list[str]]
) -> tuple[Callable[[str], object], Callable[[], list[str]], list[str]]:
    """
    ``__getattr__``, ``__dir__`` and ``__all__`` for ``package``, whose public names live in ``modules``.

    :param package: the package's ``__name__``
    :param modules: each module of the package and the names the package exports from it
    """
    home = {name: module for module, names in modules.items() for name in names}

    def __getattr__(name: str) -> object:
        if name not in home:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(home[name]), name)
        setattr(sys.modules[package], name, value)  # the next lookup is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(home))

    return __getattr__, __dir__, sorted(home)
