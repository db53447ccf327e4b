"""Frames and movies: modules coloured by state, target slots as outlines, bonds as lines."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from .configuration import MODULE_RADIUS
from .policies import scripted_policy

COLOURS = {
    "idle": "#4c72b0",  # holding still, not yet on its slot
    "moving": "#dd8452",
    "done": "#55a868",
    "conflict": "#c44e52",  # caused a conflict this step
}
FRAME_INCHES = 5.0
FRAME_DPI = 96  # 480 x 480 pixel frames
# World margin around the modules and slots, in module diameters.
VIEW_MARGIN = 1.0


class Renderer:
    """Draws an env's current state into an RGB array (matplotlib's Agg canvas, no screen)."""

    def __init__(self):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.figure = Figure(figsize=(FRAME_INCHES, FRAME_INCHES), dpi=FRAME_DPI)
        self.canvas = FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_axes([0, 0, 1, 1])
        self._window = None

    def draw(self, env) -> np.ndarray:
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle

        positions = env.world.positions
        slots = env.target_configuration().positions
        axes = self.axes
        axes.clear()
        axes.set_aspect("equal")
        axes.axis("off")
        everything = np.vstack([positions, slots])
        low, high = everything.min(axis=0) - VIEW_MARGIN, everything.max(axis=0) + VIEW_MARGIN
        centre, half = (low + high) / 2, (high - low).max() / 2
        axes.set_xlim(centre[0] - half, centre[0] + half)
        axes.set_ylim(centre[1] - half, centre[1] + half)
        for x, y in slots:
            axes.add_patch(
                Circle((x, y), MODULE_RADIUS, fill=False, linestyle="--", edgecolor="0.6")
            )
        rows, cols = np.nonzero(np.triu(env.world.adjacency, k=1))
        segments = np.stack([positions[rows], positions[cols]], axis=1)
        axes.add_collection(LineCollection(segments, colors="0.15", linewidths=1.5, zorder=3))
        for i, (x, y) in enumerate(positions):
            axes.add_patch(
                Circle((x, y), MODULE_RADIUS * 0.96, color=COLOURS[module_state(env, i)], zorder=2)
            )
        axes.text(
            0.02,
            0.97,
            f"{env.pair_name}  step {env.steps}",
            transform=axes.transAxes,
            va="top",
            fontsize=10,
        )
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def show(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if self._window is None:
            plt.ion()
            self._window = plt.figure("freeform_reconfig")
            self._image = self._window.add_subplot().imshow(frame)
            self._window.axes[0].axis("off")
        else:
            self._image.set_data(frame)
        self._window.canvas.draw_idle()
        plt.pause(0.001)

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window)
            self._window = None


def module_state(env, index: int) -> str:
    if env.last_conflicts[index].any():
        return "conflict"
    if env.last_moved[index]:
        return "moving"
    if env.done_mask[index]:
        return "done"
    return "idle"


def record_episode(
    env,
    path,
    *,
    policy: Callable[[dict], dict] = scripted_policy,
    seed: int | None = None,
    fps: int | None = None,
) -> dict[str, float]:
    """Run one episode of a ``render_mode="rgb_array"`` env and write it as GIF or MP4.

    Returns the episode's metrics. The format follows the suffix of ``path`` (``.gif`` needs
    only Pillow; ``.mp4`` needs imageio's ffmpeg plugin).
    """
    if env.render_mode != "rgb_array":
        raise ValueError(f"record_episode needs render_mode='rgb_array', got {env.render_mode!r}")
    observations, _ = env.reset(seed=seed)
    frames = [env.render()]
    metrics = {}
    while env.agents:
        observations, _, _, _, infos = env.step(policy(observations))
        frames.append(env.render())
        metrics = next(iter(infos.values())).get("episode_metrics", metrics)
    write_movie(frames, path, fps=fps or env.metadata["render_fps"])
    return metrics


def write_movie(frames, path, *, fps: int) -> Path:
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path
