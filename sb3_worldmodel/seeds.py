"""
Episode seed ranges, disjoint and named, so that no reported track played a part in training or in any choice::

    collection   [0, 900_000)              world-model data (``sb3-wm collect --seed S`` uses S, S+1, ...)
    selection    [900_000, 1_000_000)      checks during training (the same seeds at every check)
    validation   [1_000_000, 1_500_000)    every choice a person makes: recipe settings, which run to ship
    test         [1_500_000, 2_000_000)    reporting only: no setting, run or checkpoint is chosen on it
    training     [2_000_000, 2**31)        training episodes (SB3 env seeds, CMA-ES generation seeds)

``sb3-wm evaluate --split NAME`` plays the first N seeds of ``validation`` or ``test``; every results file says
which split its episodes came from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sb3_worldmodel.errors import UserError


@dataclass(frozen=True)
class SeedSplit:
    """A named range of episode seeds, ``start`` .. ``stop - 1``."""

    name: str
    """The split's name: what results files and ``--split`` call it."""
    start: int
    """First seed."""
    stop: int
    """One past the last seed."""
    purpose: str
    """What the split is for, in a few words."""

    def __contains__(self, seed: int) -> bool:
        return self.start <= seed < self.stop

    def seeds(self, episodes: int) -> list[int]:
        """The split's first ``episodes`` seeds.

        :raises UserError: ``episodes`` not positive, or more than the split holds
        """
        if episodes <= 0:
            raise UserError(f"episodes must be a positive number of episodes, got {episodes}")
        if episodes > self.stop - self.start:
            raise UserError(f"the {self.name} split holds {self.stop - self.start:,} seeds, not {episodes:,}")
        return list(range(self.start, self.start + episodes))


COLLECTION = SeedSplit("collection", 0, 900_000, "world-model data")
SELECTION = SeedSplit("selection", 900_000, 1_000_000, "checks during training")
VALIDATION = SeedSplit("validation", 1_000_000, 1_500_000, "every choice: recipe settings, the run to ship")
TEST = SeedSplit("test", 1_500_000, 2_000_000, "reporting only: nothing is chosen on it")
TRAINING = SeedSplit("training", 2_000_000, 2**31, "training episodes")
SPLITS: dict[str, SeedSplit] = {s.name: s for s in (COLLECTION, SELECTION, VALIDATION, TEST, TRAINING)}
EVALUATION_SPLITS = (VALIDATION.name, TEST.name)
"""The splits ``sb3-wm evaluate`` and ``sb3-wm study`` score on."""


def get_split(name: str) -> SeedSplit:
    """The evaluation split called ``name``.

    :raises UserError: not one of :data:`EVALUATION_SPLITS`
    """
    if name not in EVALUATION_SPLITS:
        raise UserError(f"split: unknown split {name!r}; choose one of {', '.join(EVALUATION_SPLITS)}")
    return SPLITS[name]


def split_of(seeds: Sequence[int]) -> str | None:
    """The name of the split that holds every one of ``seeds``; None if they are empty or span several."""
    for split in SPLITS.values():
        if seeds and all(seed in split for seed in seeds):
            return split.name
    return None
