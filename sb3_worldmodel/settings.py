"""
Typed settings: every YAML file of settings (agents, training, pipeline) and every config dataclass goes
through :func:`load_settings`, which gives one line naming the file (or flag) and the key for an unknown key,
a value of the wrong type or one out of its range.

A field's range is part of its type, so it is written once, beside the default::

    @dataclass
    class Example:
        n_envs: Positive[int] = 16     # >= 1
        lr: Positive[float] = 1e-4     # > 0 and finite
        dropout: Fraction = 0.1        # in [0, 1)
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import os
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar, Union

from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import read_yaml

T = TypeVar("T")


@dataclass(frozen=True)
class Range:
    """Bounds of a numeric setting (None: unbounded on that side); ``low_open``/``high_open`` exclude the bound."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def check(self, value: float) -> str | None:
        """None if ``value`` is inside, else what it must be."""
        if isinstance(value, float) and not math.isfinite(value):
            return "must be a finite number"
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return f"must be {'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return f"must be {'<' if self.high_open else '<='} {self.high:g}"
        return None


class _Bounded:
    def __init__(self, int_range: Range, float_range: Range) -> None:
        self.ranges = {int: int_range, float: float_range}

    def __getitem__(self, kind: type) -> Any:
        return Annotated[kind, self.ranges[kind]]


Positive = _Bounded(Range(low=1), Range(low=0, low_open=True))
"""``Positive[int]``: >= 1; ``Positive[float]``: > 0 and finite."""
NonNegative = _Bounded(Range(low=0), Range(low=0))
"""``NonNegative[int]`` / ``NonNegative[float]``: >= 0 (and finite)."""
Fraction = Annotated[float, Range(low=0, high=1, high_open=True)]
"""A float in [0, 1)."""
Probability = Annotated[float, Range(low=0, high=1)]
"""A float in [0, 1]."""


def _strip(hint: Any) -> tuple[Any, Range | None]:
    if typing.get_origin(hint) is Annotated:
        base, *extras = typing.get_args(hint)
        return base, next((e for e in extras if isinstance(e, Range)), None)
    return hint, None


def value_range(hint: Any) -> Range | None:
    """The :class:`Range` of a setting's type hint (``Positive[int]``, ``NonNegative[int] | None``, ...), if any."""
    hint, bounds = _strip(hint)
    if typing.get_origin(hint) in (Union, types.UnionType):
        options = [option for option in typing.get_args(hint) if option is not type(None)]
        if len(options) == 1:
            return bounds or _strip(options[0])[1]
    return bounds


def coerce(name: str, value: Any, hint: Any, where: str) -> Any:
    """
    ``value`` as the type ``hint`` asks for (YAML's "1e-4" string is a float), range-checked.

    :raises UserError: "WHERE: NAME must be ..., got VALUE"
    """
    hint, bounds = _strip(hint)
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        hint, inner_bounds = _strip(next(option for option in options if option is not type(None)))
        bounds = bounds or inner_bounds
        origin = typing.get_origin(hint)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: {name} must be a list, got {value!r}")
        return [coerce(name, v, item, where) for v in value]
    if origin is dict:
        if not isinstance(value, dict):
            raise UserError(f"{where}: {name} must be a mapping, got {value!r}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise UserError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise UserError(f"{where}: {name} must be an integer, got {value!r}")
        value = int(value)
    elif hint is float:
        if isinstance(value, bool):
            raise UserError(f"{where}: {name} must be a number, got {value!r}")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise UserError(f"{where}: {name} must be a number, got {value!r}") from None
    elif hint is str and not isinstance(value, str):
        raise UserError(f"{where}: {name} must be a string, got {value!r}")
    if bounds is not None:
        problem = bounds.check(value)
        if problem:
            raise UserError(f"{where}: {name} {problem}, got {value!r}")
    return value


def validate(settings: Any, where: str | None = None) -> None:
    """
    Check every field of a settings dataclass against its type and range (call it from ``__post_init__``).

    :raises UserError: the first field that is off
    """
    where = where or f"{type(settings).__name__}"
    hints = typing.get_type_hints(type(settings), include_extras=True)
    for f in dataclasses.fields(settings):
        if f.name.startswith("_"):
            continue
        setattr(settings, f.name, coerce(f.name, getattr(settings, f.name), hints[f.name], where))


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """
    The docstrings of a settings dataclass's fields (the string below each field), each from the most general
    class that documents it: what the field means wherever it is used, not a subclass's note on its default.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            for name, doc in _own_field_docs(klass).items():
                docs.setdefault(name, doc)
    return docs


@functools.cache
def _own_field_docs(cls: type) -> dict[str, str]:
    """The docstrings of the fields ``cls`` itself declares."""
    body = ast.parse(inspect.cleandoc("\n" + inspect.getsource(cls))).body[0].body
    return {
        statement.target.id: inspect.cleandoc(following.value.value)
        for statement, following in zip(body, body[1:], strict=False)
        if isinstance(statement, ast.AnnAssign)
        and isinstance(statement.target, ast.Name)
        and isinstance(following, ast.Expr)
        and isinstance(following.value, ast.Constant)
        and isinstance(following.value.value, str)
    }


def load_settings(
    cls: type[T],
    source: str | os.PathLike | dict[str, Any] | T | None = None,
    where: str | None = None,
    kind: str = "",
    **overrides: Any,
) -> T:
    """
    A settings dataclass from its defaults, then ``source`` (a YAML file, a dict or an instance), then
    ``overrides`` (None values are ignored: flags the user did not give).

    :param where: how errors name the source (default: ``config 'FILE'`` for a file, else the class name)
    :param kind: what the settings are for, in the unknown-key error ("ppo": "unknown ppo setting(s) ...")
    :raises UserError: unreadable file, unknown key, wrong type or out-of-range value (one line, naming the key)
    """
    if isinstance(source, cls):
        values, label = dataclasses.asdict(source), where or cls.__name__
    elif source is None:
        values, label = {}, where or cls.__name__
    elif isinstance(source, dict):
        values, label = dict(source), where or cls.__name__
    elif isinstance(source, (str, os.PathLike)):
        values, label = read_yaml(source), where or f"config '{source}'"
    else:
        raise UserError(f"{where or cls.__name__}: got a {type(source).__name__}, expected a {cls.__name__}")
    values.update({key: value for key, value in overrides.items() if value is not None})
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - known)
    if unknown:
        what = f"{kind} setting(s)" if kind else "setting(s)"
        raise UserError(f"{label}: unknown {what} {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    hints = typing.get_type_hints(cls, include_extras=True)
    coerced = {key: coerce(key, value, hints[key], label) for key, value in values.items()}
    try:
        return cls(**coerced)
    except UserError as exc:
        raise UserError(f"{label}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise UserError(f"{label}: {exc}") from None
