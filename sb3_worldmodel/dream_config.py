"""
The dreams' settings without torch: :class:`DreamConfig` (how ``sb3-wm train --dream`` dreams) and the defaults of
a dream's video (``sb3-wm dream``), so that the command line shows them without importing the dream envs (torch,
SB3). :mod:`sb3_worldmodel.dream`, whose envs dream with them, imports them from here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from sb3_worldmodel.errors import UserError

DREAM_MAX_STEPS = 1000
"""CarRacing-v3's time limit, the dream's default."""


@dataclass
class DreamConfig:
    """How dreams are dreamt: recorded in agent.json by ``sb3-wm train --dream``."""

    temperature: float = 1.0
    """MDN temperature: mixture logits / T, sigmas x sqrt(T)."""
    starts: list[str] | None = None
    """Rollout folders whose first frames start the dreams (None: a fresh real reset per dream)."""
    done_threshold: float = 0.5
    """A step terminates when the done head's probability exceeds this."""
    max_episode_steps: int = DREAM_MAX_STEPS
    """Dreams are cut after this many steps."""

    def __post_init__(self) -> None:
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise UserError(f"temperature must be a positive number, got {self.temperature}")
        if not 0 < self.done_threshold < 1:
            raise UserError(f"dream done_threshold must be in (0, 1), got {self.done_threshold}")
        if self.max_episode_steps < 1:
            raise UserError(f"dream max_episode_steps must be >= 1, got {self.max_episode_steps}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# The defaults of :func:`~sb3_worldmodel.dream.write_dream_video` (``sb3-wm dream --video``).
VIDEO_STEPS = 300
"""Dream steps in the video, at most."""
VIDEO_TEMPERATURE = 1.0
"""The video's MDN temperature."""
VIDEO_SEED = 0
"""Seed of the video's dream (its start and its samples)."""
VIDEO_FPS = 50
"""Frames per second of the video (CarRacing's own)."""
