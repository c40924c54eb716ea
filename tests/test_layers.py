"""
The package's layer order (docs/architecture.md): each layer imports only from the layers below it, and no
module imports another in a cycle. Every import counts: module-level, function-local and ``TYPE_CHECKING`` ones.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "sb3_worldmodel"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

LAYERS: list[tuple[str, ...]] = [
    ("_lazy", "_version", "errors", "files", "settings", "seeds", "stats", "train"),  # foundation: files, settings,
    # seed splits, statistics over runs
    ("parallel",),  # backend settings, Ray (the only module that imports it)
    ("envs",),  # fast CarRacing, env factory
    ("data",),  # rollout format, collection, datasets, preprocessing
    ("models",),  # ConvVAE, MDRNN, WorldModel, checkpoints
    ("training",),  # the epoch loop of the VAE and the MDN-RNN
    ("wrappers", "dream", "dream_config"),  # WorldModelObsWrapper, VecWorldModel; the dream envs, their settings
    ("agents",),  # agent folders, registry, CMA-ES, SB3 algorithms, pixel baselines, episodes
    ("evaluate", "play", "curves"),  # sb3-wm evaluate, play, curves
    ("study", "results"),  # sb3-wm study, results
    ("pipeline",),  # config, stages, report
    ("bench", "bench_sections"),  # every benchmark
    ("cli",),  # sb3-wm
]
"""Bottom to top: the first part of a module's name below the package picks its layer."""


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def read_imports(root: Path) -> dict[str, set[str]]:
    """Every module of the package under ``root`` and the package modules it imports, of every kind."""
    package = root.name
    files = {module_name(path, root): path for path in root.rglob("*.py")}
    known = set(files)
    imports: dict[str, set[str]] = {}
    for name, path in files.items():
        found: set[str] = set()
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolve against this module's package
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                targets = [source]
                targets += [f"{source}.{alias.name}" for alias in node.names if f"{source}.{alias.name}" in known]
            for target in targets:
                if target == package or target.startswith(package + "."):
                    # "import a.b.c" imports a.b.c; keep the longest known prefix
                    while target not in known and "." in target:
                        target = target.rsplit(".", 1)[0]
                    if target != name:
                        found.add(target)
        imports[name] = found
    return imports


def layer_of(module: str, package: str = PACKAGE) -> int:
    if module == package:
        return len(LAYERS)  # the package's public facade re-exports from every layer: above them all
    first = module.split(".")[1]
    for index, names in enumerate(LAYERS):
        if first in names:
            return index
    raise AssertionError(f"{module}: in no layer of tests/test_layers.py; add its folder to LAYERS")


def layer_violations(imports: dict[str, set[str]], package: str = PACKAGE) -> list[str]:
    problems = []
    for module, targets in sorted(imports.items()):
        for target in sorted(targets):
            if target == package:
                problems.append(f"{module} imports the package root {package} (import from the module that defines it)")
            elif layer_of(target, package) > layer_of(module, package):
                problems.append(f"{module} imports {target}, a higher layer")
    return problems


def find_cycle(imports: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (as a list of modules, first repeated last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        stack.append(module)
        for target in sorted(imports.get(module, ())):
            if state.get(target) == 1:
                return stack[stack.index(target) :] + [target]
            if target not in state:
                cycle = visit(target)
                if cycle:
                    return cycle
        stack.pop()
        state[module] = 2
        return None

    for module in sorted(imports):
        if module not in state:
            cycle = visit(module)
            if cycle:
                return cycle
    return None


def test_every_module_is_in_a_layer():
    for module in read_imports(ROOT):
        layer_of(module)


def test_imports_follow_the_layer_order():
    assert layer_violations(read_imports(ROOT)) == []


def test_no_import_cycle():
    cycle = find_cycle(read_imports(ROOT))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_only_parallel_ray_imports_ray():
    importers = []
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            if any(n == "ray" or n.startswith("ray.") for n in names):
                importers.append(module_name(path, ROOT))
    assert sorted(set(importers)) == [f"{PACKAGE}.parallel.ray"]


@pytest.fixture
def toy_package(tmp_path: Path) -> Path:
    root = tmp_path / PACKAGE
    for folder in ("envs", "data"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    return root


def test_checker_finds_a_function_local_upward_import_and_a_cycle(toy_package: Path):
    (toy_package / "envs" / "factory.py").write_text(
        "def make():\n    from sb3_worldmodel.data.rollouts import Rollout\n    return Rollout\n"
    )
    (toy_package / "data" / "rollouts.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sb3_worldmodel.envs import factory\n"
    )
    imports = read_imports(toy_package)
    assert imports["sb3_worldmodel.envs.factory"] == {"sb3_worldmodel.data.rollouts"}
    assert layer_violations(imports) == [
        "sb3_worldmodel.envs.factory imports sb3_worldmodel.data.rollouts, a higher layer"
    ]
    assert find_cycle(imports) is not None


def test_checker_flags_imports_of_the_package_root(toy_package: Path):
    (toy_package / "data" / "meta.py").write_text("from sb3_worldmodel import __version__\n")
    problems = layer_violations(read_imports(toy_package))
    assert problems and "package root" in problems[0]


def test_every_name_a_package_exports_imports_from_its_module():
    import importlib

    for path in sorted(ROOT.rglob("__init__.py")):
        package = importlib.import_module(module_name(path, ROOT))
        for name in package.__all__:
            getattr(package, name)  # AttributeError (or ImportError) names the broken entry
        assert set(package.__all__) <= set(dir(package))
        with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
            package.no_such_name  # noqa: B018
