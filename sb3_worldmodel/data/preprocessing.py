"""How a raw env frame becomes a VAE input: optional crop, then a resize to 64x64 (INTER_AREA)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Preprocessing:
    """How a raw env frame becomes a VAE input. Stored in the checkpoint and applied by the wrappers."""

    image_size: int = 64
    """Side of the square image the VAE sees."""
    crop: list[int] | None = None
    """Optional [top, bottom, left, right] pixel rows/columns kept (Python slice bounds) before resizing."""
    interpolation: str = "area"
    """OpenCV interpolation for the resize: "area" (cv2.INTER_AREA) or "linear"."""

    def __post_init__(self) -> None:
        if self.interpolation not in _INTERPOLATIONS:
            raise ValueError(
                f"Preprocessing.interpolation: {self.interpolation!r} is not one of {list(_INTERPOLATIONS)}"
            )
        if self.crop is not None and len(self.crop) != 4:
            raise ValueError(f"Preprocessing.crop: expected [top, bottom, left, right], got {self.crop!r}")

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames (H, W, 3) or (N, H, W, 3) -> uint8 (..., image_size, image_size, 3)."""
        frames = np.asarray(frames)
        if frames.ndim == 3:
            return self._one(frames)
        return np.stack([self._one(frame) for frame in frames]) if len(frames) else frames[:, :0, :0]

    def _one(self, frame: np.ndarray) -> np.ndarray:
        if self.crop is not None:
            top, bottom, left, right = self.crop
            frame = frame[top:bottom, left:right]
        size = (self.image_size, self.image_size)
        if frame.shape[:2] == size:
            return np.ascontiguousarray(frame)
        import cv2  # here, not above: the configs that hold a Preprocessing import without OpenCV

        return cv2.resize(frame, size, interpolation=getattr(cv2, _INTERPOLATIONS[self.interpolation]))


_INTERPOLATIONS = {"area": "INTER_AREA", "linear": "INTER_LINEAR"}
"""Each interpolation's OpenCV flag, by name."""
