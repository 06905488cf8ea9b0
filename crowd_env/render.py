"""Draw episodes: robot (yellow), humans (green when observed, red when not), goal (red star), FOV wedge."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Wedge
from PIL import Image

from crowd_env.config import EnvConfig


def _extent(cfg: EnvConfig) -> tuple[float, float]:
    if cfg.arena_size is not None:
        return cfg.arena_size[0] / 2, cfg.arena_size[1] / 2
    half = max(cfg.circle_radius if cfg.scenario == "circle_crossing" else cfg.square_width / 2,
               cfg.robot_goal_distance / 2) + 1.5
    return half, half


def _draw(ax, cfg: EnvConfig, frames: list[dict], t: int, goal: np.ndarray, radius: np.ndarray, title: str,
          limits: tuple[float, float, float, float] | None = None) -> None:
    # Remove what the previous frame drew rather than ax.clear(): clearing rebuilds the axes, ticks and all,
    # which was most of a frame's time (a clip of 25 frames: 2.2 s -> see crowd_env tests).
    for artist in [*ax.lines, *ax.patches, *ax.texts, *ax.collections]:
        artist.remove()
    if limits is None:
        hx, hy = _extent(cfg)
        limits = (-hx, hx, -hy, hy)
    ax.set_xlim(*limits[:2])
    ax.set_ylim(*limits[2:])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    frame = frames[t]
    trail = np.array([f["robot_pos"] for f in frames[: t + 1]])
    ax.plot(trail[:, 0], trail[:, 1], color="goldenrod", lw=1, alpha=0.7)
    ax.plot(*goal, marker="*", color="red", markersize=14, linestyle="none")
    rx, ry = frame["robot_pos"]
    heading = math.degrees(frame["robot_heading"])
    if cfg.fov_deg < 360:
        ax.add_patch(Wedge((rx, ry), 3.0, heading - cfg.fov_deg / 2, heading + cfg.fov_deg / 2,
                           color="gold", alpha=0.15))
    ax.add_patch(Circle((rx, ry), cfg.robot_radius, color="gold", ec="black", zorder=3))
    for i, (px, py) in enumerate(frame["human_pos"]):
        color = "tab:green" if frame["visible"][i] else "tab:red"
        ax.add_patch(Circle((px, py), radius[i], fc=color, ec="black", alpha=0.8, zorder=2))
        ax.text(px, py, str(i + 1), ha="center", va="center", fontsize=7, zorder=4)
    ax.set_title(f"{title}  t = {frame['time']:.2f} s".strip(), fontsize=9)


def draw_frame(ax, cfg: EnvConfig, frames: list[dict], t: int, goal: np.ndarray, radius: np.ndarray,
               title: str = "", limits: tuple[float, float, float, float] | None = None) -> None:
    """Draw step ``t`` of a recorded trajectory into ``ax`` (robot, its trail and FOV, humans, goal); ``limits``
    (x0, x1, y0, y1) instead of the arena's extent, e.g. for a segment drawn in its own frame. Each frame holds
    ``robot_pos``, ``robot_heading`` (rad), ``human_pos`` (N, 2), ``visible`` (N,) and ``time`` (s)."""
    _draw(ax, cfg, frames, t, goal, radius, title, limits)


def render_frame(cfg: EnvConfig, frames: list[dict], goal: np.ndarray, radius: np.ndarray, t: int = -1,
                 title: str = "") -> np.ndarray:
    """RGB array (H, W, 3) of step ``t`` of a recorded trajectory."""
    fig, ax = plt.subplots(figsize=(5, 5), dpi=80)
    try:
        _draw(ax, cfg, frames, t % len(frames), goal, radius, title)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)


def write_gif(fig, draw: Callable[[int], None], frames: int, path: str | Path, fps: int = 8) -> Path:
    """Call ``draw(t)`` for t = 0..frames-1 on ``fig`` and write the frames as a looping GIF; closes ``fig``."""
    if frames < 1:
        plt.close(fig)
        raise ValueError(f"write_gif: need at least one frame, got {frames}")
    images = []
    try:
        for t in range(frames):
            draw(t)
            fig.canvas.draw()
            images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    finally:
        plt.close(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def save_episode_gif(cfg: EnvConfig, frames: list[dict], goal: np.ndarray, radius: np.ndarray,
                     path: str | Path, title: str = "", fps: int = 8) -> Path:
    """Write the whole recorded trajectory as an animated GIF (one frame per step)."""
    if not frames:
        raise ValueError("save_episode_gif: no frames recorded (create the simulator with record=True)")
    fig, ax = plt.subplots(figsize=(5, 5), dpi=80)
    return write_gif(fig, lambda t: _draw(ax, cfg, frames, t, goal, radius, title), len(frames), path, fps)
