"""
``sb3-wm play``: one episode of an agent as a side-by-side video, what the car sees next to what its world model
makes of it. Panels: the real frame, the VAE's reconstruction of it, and the MDN-RNN's prediction of the next
frame (the mean of its most likely mixture component, decoded); pixel agents show the real frame and their
grayscale input. A bar on top shows the running score and the actions.

With ``trace`` the episode is also written frame by frame to a CSV file (the car's speed, the action CarRacing
received, the tiles visited, the wheels on the road), and the longest standstill is reported: the way to see why
a track scored low.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_worldmodel.agents.folder import EVAL_SEED, OBS_WORLD_MODEL, Agent, load_agent
from sb3_worldmodel.envs.factory import make_raw_env
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.files import atomic_write, check_output_file

# OpenCV, torch and the episode runner are imported where an episode is played or drawn, so that sb3-wm play --help
# (which reads play's defaults) imports none of them.

PANEL = 192
"""Side of each panel in pixels."""
BAR = 34
"""Height of the score and action bar."""
VIDEO_SUFFIXES = (".mp4", ".gif")
STANDSTILL_SPEED = 1.0
"""A car slower than this (CarRacing's speed, the norm of the hull's velocity) stands still."""


class _LastFrames(gym.Wrapper):
    """Keeps the raw frames before and after the last step, and CarRacing's action of that step, under the agent's
    observation and action wrappers."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.frame: np.ndarray | None = None
        self.previous: np.ndarray | None = None
        self.action: np.ndarray | None = None

    def reset(self, **kwargs):
        self.frame, info = self.env.reset(**kwargs)
        return self.frame, info

    def step(self, action):
        self.previous, self.action = self.frame, np.asarray(action)
        self.frame, *rest = self.env.step(action)
        return (self.frame, *rest)


@dataclass(frozen=True)
class TraceRow:
    """One env frame of a played episode, as ``--trace`` writes it."""

    frame: int
    """Env frames so far, this one included."""
    reward: float
    """CarRacing's reward for this frame."""
    episode_return: float
    """The return so far."""
    speed: float
    """The car's speed after the frame (the norm of the hull's velocity; CarRacing's speed bar)."""
    steer: float
    """The action CarRacing received (after the agent's action map; each frame of an action repeat)."""
    gas: float
    brake: float
    tiles: int
    """Track tiles visited so far."""
    track_tiles: int
    """Tiles of the whole track."""
    wheels_on_road: int
    """Wheels (of 4) touching a road tile after the frame: 0 when the car is on the grass."""


class _Trace(gym.Wrapper):
    """Appends a :class:`TraceRow` to ``rows`` for every frame of the CarRacing env it wraps."""

    def __init__(self, env: gym.Env, rows: list[TraceRow]) -> None:
        super().__init__(env)
        self.rows = rows
        self.episode_return = 0.0

    def reset(self, **kwargs):
        self.rows.clear()
        self.episode_return = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.episode_return += float(reward)
        car_racing = self.env.unwrapped
        steer, gas, brake = (float(a) for a in np.ravel(action)[:3])
        self.rows.append(
            TraceRow(
                len(self.rows) + 1,
                float(reward),
                self.episode_return,
                float(np.linalg.norm(car_racing.car.hull.linearVelocity)),
                steer,
                gas,
                brake,
                int(car_racing.tile_visited_count),
                len(car_racing.track),
                sum(1 for wheel in car_racing.car.wheels if wheel.tiles),
            )
        )
        return observation, reward, terminated, truncated, info


def longest_standstill(rows: list[TraceRow]) -> tuple[int, int] | None:
    """(first frame, frames) of the longest run of frames below :data:`STANDSTILL_SPEED`, or None if none."""
    best, start = None, None
    for i, row in enumerate([*rows, None]):
        if row is not None and row.speed < STANDSTILL_SPEED:
            start = i if start is None else start
            continue
        if start is not None and (best is None or i - start > best[1]):
            best = (rows[start].frame, i - start)
        start = None
    return best


def write_trace(path: str | os.PathLike, rows: list[TraceRow]) -> None:
    """``rows`` as a CSV file with a header of :class:`TraceRow`'s field names, written atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(field.name for field in fields(TraceRow))
            writer.writerows(astuple(row) for row in rows)

    atomic_write(path, write)


def _panel(image: np.ndarray, title: str) -> np.ndarray:
    import cv2

    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    panel = cv2.resize(image, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)
    (width, height), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
    cv2.rectangle(panel, (0, 0), (width + 8, height + 8), (0, 0, 0), thickness=-1)
    cv2.putText(panel, title, (4, height + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return panel


def _bar(width: int, score: float, step: int, action: np.ndarray) -> np.ndarray:
    import cv2

    bar = np.zeros((BAR, width, 3), dtype=np.uint8)
    steer, gas, brake = (float(a) for a in np.ravel(action)[:3])
    text = f"step {step:4d}   score {score:7.1f}   steer {steer:+.2f}  gas {gas:.2f}  brake {brake:.2f}"
    cv2.putText(bar, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return bar


class PanelRenderer:
    """Turns one step of an agent (raw frame, observation) into the side-by-side picture."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.world_model = agent.world_model if agent.obs_mode == OBS_WORLD_MODEL else None

    def _decode(self, z: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            vae = self.world_model.vae
            x = vae.decode(torch.as_tensor(z, dtype=torch.float32, device=self.world_model.device).reshape(1, -1))
            return (x[0].clamp(0, 1) * 255).round().byte().permute(1, 2, 0).cpu().numpy()

    def predicted_z(self, observation: np.ndarray) -> np.ndarray:
        """The MDN-RNN's guess of the next z from the h in ``observation``: its most likely component's mean."""
        import torch

        with torch.no_grad():
            config = self.world_model.config
            h = torch.as_tensor(observation[config.z_size :], dtype=torch.float32, device=self.world_model.device)
            output = self.world_model.mdrnn.predict((h.reshape(1, -1), None))
            best = int(output.log_pi[0].argmax())
            return output.mus[0, best].cpu().numpy()

    def render(self, frame: np.ndarray, observation: np.ndarray, next_observation: np.ndarray) -> list[np.ndarray]:
        """The panels of one step: the frame and observation before the action, the observation after it."""
        panels = [_panel(frame, "real frame")]
        if self.world_model is not None:
            z_size = self.world_model.config.z_size
            panels.append(_panel(self._decode(observation[:z_size]), "VAE reconstruction"))
            panels.append(_panel(self._decode(self.predicted_z(next_observation)), "MDN-RNN: next frame"))
        else:
            panels.append(_panel(np.asarray(observation)[-1], "agent input (gray)"))
        return panels


@dataclass
class PlayResult:
    """One played episode."""

    seed: int
    episode_return: float
    length: int
    video: Path | None
    frames: int
    """Pictures shown or written."""
    trace: Path | None = None
    """The CSV file written with ``trace``."""
    standstill: tuple[int, int] | None = None
    """With ``trace``: (first frame, frames) of the longest standstill, None if the car never stood still."""


def play_episode(
    agent: Agent,
    seed: int = EVAL_SEED,
    on_frame: Callable[[np.ndarray], None] | None = None,
    max_episode_steps: int | None = None,
    deterministic: bool | None = None,
    trace: list[TraceRow] | None = None,
) -> tuple[float, int]:
    """
    Play one episode of ``agent`` from ``reset(seed=seed)``, calling ``on_frame`` with each side-by-side picture.

    :param deterministic: act with the mean action; None: as the agent was trained to act (its ``deterministic``)
    :param trace: filled with a :class:`TraceRow` per env frame
    :return: (return, length), the same as an evaluation episode on that seed
    """
    from sb3_worldmodel.agents.episodes import Step, like_a_worker, run_episode

    raw = make_raw_env(agent.info.get("fast_env", True), None, max_episode_steps)
    recorder = _LastFrames(raw if trace is None else _Trace(raw, trace))
    env = agent.wrap_env(recorder)
    renderer = PanelRenderer(agent)

    def picture(step: Step) -> None:
        row = np.concatenate(renderer.render(recorder.previous, step.observation, step.next_observation), axis=1)
        bar = _bar(row.shape[1], step.episode_return, step.length, recorder.action)  # what CarRacing received
        on_frame(np.concatenate([bar, row], axis=0))

    try:
        with like_a_worker():
            acting = agent.acts_deterministically(deterministic)
            return run_episode(agent, env, seed, acting, on_step=None if on_frame is None else picture)
    finally:
        env.close()


class VideoFile:
    """
    RGB frames to an mp4 (OpenCV, mp4v) or a GIF (Pillow: every ``gif_every``-th frame, scaled by ``gif_scale``),
    under a temporary name until :meth:`close`; :meth:`discard` drops an unfinished one.
    """

    def __init__(self, path: Path, fps: int, gif_every: int = 3, gif_scale: float = 0.5) -> None:
        self.path, self.fps = path, fps
        self.gif = path.suffix.lower() == ".gif"
        self.gif_every, self.gif_scale = gif_every, gif_scale
        self.frames: list[np.ndarray] = []
        self.count = 0
        self.writer = None
        self.partial = path.with_name(f".{path.stem}.partial{path.suffix}")

    def add(self, frame: np.ndarray) -> None:
        import cv2

        self.count += 1
        if self.gif:
            if (self.count - 1) % self.gif_every == 0:
                size = (int(frame.shape[1] * self.gif_scale), int(frame.shape[0] * self.gif_scale))
                self.frames.append(cv2.resize(frame, size, interpolation=cv2.INTER_AREA))
            return
        if self.writer is None:
            height, width = frame.shape[:2]
            self.writer = cv2.VideoWriter(str(self.partial), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (width, height))
            if not self.writer.isOpened():
                raise UserError(f"video '{self.path}': OpenCV cannot write an mp4 file there")
        self.writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        if self.gif:
            from PIL import Image

            images = [
                Image.fromarray(frame).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for frame in self.frames
            ]
            duration = round(1000 * self.gif_every / self.fps)

            def write(tmp: str) -> None:
                images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0)

            atomic_write(self.path, write)
            return
        if self.writer is not None:
            self.writer.release()
            os.replace(self.partial, self.path)

    def discard(self) -> None:
        if self.writer is not None:
            self.writer.release()
        self.partial.unlink(missing_ok=True)


def play(
    agent: Agent | str | os.PathLike,
    video: str | os.PathLike | None = None,
    seed: int = EVAL_SEED,
    which: str = "best",
    max_episode_steps: int | None = None,
    fps: int = 50,
    trace: str | os.PathLike | None = None,
    deterministic: bool | None = None,
) -> PlayResult:
    """
    ``sb3-wm play``: one episode as a side-by-side video file (.mp4 or .gif), or in a window without ``video``
    or ``trace``.

    :param agent: an agent folder (or ``Agent``)
    :param video: the file to write; None: show the episode in a window (needs a display), unless ``trace``
    :param seed: the episode's seed (default: the first evaluation seed)
    :param which: "best" or "last" model of the folder
    :param max_episode_steps: cut the episode after this many steps (None: CarRacing's 1000)
    :param fps: frames per second of the video (CarRacing runs at 50)
    :param trace: also write the episode frame by frame to this .csv file (:class:`TraceRow`'s columns)
    :param deterministic: act with the mean action; None: as the agent was trained to act (its ``deterministic``)
    :raises UserError: a bad agent folder, video suffix or output path, or no display for a window
    """
    if not isinstance(agent, Agent):
        agent = load_agent(agent, which)
    if seed < 0:
        raise UserError(f"seed must be >= 0, got {seed}")
    trace_path = None if trace is None else _check_trace_path(trace)
    rows: list[TraceRow] | None = None if trace is None else []
    if video is None:
        if trace is None:
            return _play_in_window(agent, seed, max_episode_steps, fps, deterministic)
        episode_return, length = play_episode(agent, seed, None, max_episode_steps, deterministic, rows)
        result = PlayResult(seed, episode_return, length, None, 0)
    else:
        result = _play_to_file(agent, Path(video), seed, max_episode_steps, fps, rows, deterministic)
    if trace_path is not None:
        write_trace(trace_path, rows)
        result.trace, result.standstill = trace_path, longest_standstill(rows)
    return result


def _check_trace_path(trace: str | os.PathLike) -> Path:
    path = Path(trace)
    if path.suffix.lower() != ".csv":
        raise UserError(f"trace '{path}': give a .csv file name")
    return check_output_file(path, f"trace '{path}'")


def _play_to_file(
    agent: Agent,
    path: Path,
    seed: int,
    max_episode_steps: int | None,
    fps: int,
    rows: list[TraceRow] | None,
    deterministic: bool | None,
) -> PlayResult:
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"video '{path}': give a .mp4 or .gif file name")
    if path.is_dir():
        raise UserError(f"video '{path}': is a folder; give a file name ending in .mp4 or .gif")
    if any(parent.exists() and not parent.is_dir() for parent in path.parents):
        raise UserError(f"video '{path}': a folder on its path is a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = VideoFile(path, fps)
    try:
        episode_return, length = play_episode(agent, seed, writer.add, max_episode_steps, deterministic, rows)
    except BaseException:
        writer.discard()
        raise
    writer.close()
    return PlayResult(seed, episode_return, length, path, writer.count)


def _play_in_window(
    agent: Agent, seed: int, max_episode_steps: int | None, fps: int, deterministic: bool | None
) -> PlayResult:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UserError("play: no display to open a window on; give video (a .mp4 or .gif file) to write instead")
    import pygame

    pygame.init()
    clock = pygame.time.Clock()
    screen: Any = None
    frames = 0

    def show(frame: np.ndarray) -> None:
        nonlocal screen, frames
        if screen is None:
            screen = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
            pygame.display.set_caption("sb3-wm play")
        pygame.event.pump()
        screen.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        pygame.display.flip()
        clock.tick(fps)
        frames += 1

    try:
        episode_return, length = play_episode(agent, seed, show, max_episode_steps, deterministic)
    finally:
        pygame.quit()
    return PlayResult(seed, episode_return, length, None, frames)
