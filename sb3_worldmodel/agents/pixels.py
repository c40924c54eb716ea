"""The pixel baselines: 2 stacked 64x64 grayscale frames through the VAE encoder's conv layers -> 512."""

from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_worldmodel.data.preprocessing import Preprocessing
from sb3_worldmodel.models.vae import encoder_layers


class GrayscaleFrame(gym.ObservationWrapper):
    """
    96x96x3 frame -> ``image_size`` x ``image_size`` grayscale uint8 frame: the world model's
    :class:`~sb3_worldmodel.data.preprocessing.Preprocessing` resize, then RGB -> gray.

    :param env: an env with RGB uint8 frames
    :param preprocessing: the resize (and optional crop) applied before the grayscale conversion
    """

    def __init__(self, env: gym.Env, preprocessing: Preprocessing | None = None) -> None:
        super().__init__(env)
        self.preprocessing = preprocessing or Preprocessing()
        size = self.preprocessing.image_size
        self.observation_space = spaces.Box(0, 255, (size, size), np.uint8)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(self.preprocessing(observation), cv2.COLOR_RGB2GRAY)


def wrap_pixels(env: gym.Env, image_size: int = 64, frame_stack: int = 2, interpolation: str = "area") -> gym.Env:
    """The pixel baselines' observation: ``frame_stack`` stacked grayscale frames, (frame_stack, size, size) uint8."""
    preprocessing = Preprocessing(image_size=image_size, interpolation=interpolation)
    return gym.wrappers.FrameStackObservation(GrayscaleFrame(env, preprocessing), frame_stack)


class PixelEncoderCNN(BaseFeaturesExtractor):
    """
    The pixel baselines' convolutional component: the VAE encoder's 4 conv layers (32, 64, 128, 256
    channels, kernel 4, stride 2, ReLU) -> Linear -> features_dim + ReLU.

    :param observation_space: channel-first uint8 images (SB3 scales them to [0, 1])
    :param features_dim: output size (512 in the paper)
    """

    def __init__(self, observation_space: spaces.Box, features_dim: int = 512) -> None:
        super().__init__(observation_space, features_dim)
        assert len(observation_space.shape) == 3, (
            f"PixelEncoderCNN needs (channels, height, width) images, got shape {observation_space.shape}; "
            "wrap the env with sb3_worldmodel.agents.wrap_pixels"
        )
        channels = observation_space.shape[0]
        self.cnn = encoder_layers(channels)
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))
