"""Frames and movies: modules coloured by state, target slots as outlines, bonds as lines.

A `Renderer` fits its view to each frame's modules and slots unless it is given fixed
``bounds``; `fixed_bounds` computes them once, from an episode's start and target, so that a
movie keeps one camera for the whole episode (`record_episode(fixed_camera=True)`).
"""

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
# A fixed camera sees the start and the target only: modules on their way may stray beyond
# both, so it keeps a wider margin.
FIXED_VIEW_MARGIN = 2.0

Bounds = tuple[tuple[float, float], tuple[float, float]]  # ((x_low, y_low), (x_high, y_high))


def view_bounds(points: np.ndarray, margin: float) -> Bounds:
    """The square view that holds ``points`` (M x 2) with ``margin`` diameters around them."""
    low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
    centre, half = (low + high) / 2, (high - low).max() / 2
    return (
        (float(centre[0] - half), float(centre[1] - half)),
        (float(centre[0] + half), float(centre[1] + half)),
    )


def fixed_bounds(env, margin: float = FIXED_VIEW_MARGIN) -> Bounds:
    """One view for a whole episode of a freshly reset ``env``: its start configuration and
    target slots, with ``margin`` diameters around them."""
    return view_bounds(
        np.vstack([env.world.positions, env.target_configuration().positions]), margin
    )


class Renderer:
    """Draws an env's current state into an RGB array (matplotlib's Agg canvas, no screen).

    Args:
        bounds: A fixed view ((x_low, y_low), (x_high, y_high)) for every frame; None fits the
            view to each frame's modules and slots.
    """

    def __init__(self, bounds: Bounds | None = None):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.figure = Figure(figsize=(FRAME_INCHES, FRAME_INCHES), dpi=FRAME_DPI)
        self.canvas = FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_axes([0, 0, 1, 1])
        self._window = None
        self.bounds = bounds

    def draw(self, env, caption: str | None = None) -> np.ndarray:
        """The frame of ``env``'s current state; ``caption`` is an extra line under the title."""
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle

        positions = env.world.positions
        slots = env.target_configuration().positions
        axes = self.axes
        axes.clear()
        axes.set_aspect("equal")
        axes.axis("off")
        low, high = self.bounds or view_bounds(np.vstack([positions, slots]), VIEW_MARGIN)
        axes.set_xlim(low[0], high[0])
        axes.set_ylim(low[1], high[1])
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
            f"{env.pair_name}  step {env.steps}" + (f"\n{caption}" if caption else ""),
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
    fixed_camera: bool = False,
    caption: Callable | None = None,
) -> dict[str, float]:
    """Run one episode of a ``render_mode="rgb_array"`` env and write it as GIF or MP4.

    Args:
        fixed_camera: One view for the whole episode (`fixed_bounds` of the start and
            target); else each frame is fitted to its modules and slots.
        caption: ``caption(env) -> str``, a line drawn on each frame under the step.

    Returns the episode's metrics. The format follows the suffix of ``path`` (``.gif`` needs
    only Pillow; ``.mp4`` needs imageio's ffmpeg plugin). One frame for the start and one
    per step.
    """
    if env.render_mode != "rgb_array":
        raise ValueError(f"record_episode needs render_mode='rgb_array', got {env.render_mode!r}")
    observations, _ = env.reset(seed=seed)
    renderer = Renderer(fixed_bounds(env) if fixed_camera else None)

    def frame():
        return renderer.draw(env, caption(env) if caption is not None else None)

    frames = [frame()]
    metrics = {}
    while env.agents:
        observations, _, _, _, infos = env.step(policy(observations))
        frames.append(frame())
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
