"""Frames show the state; episodes are written as GIFs."""

import imageio.v3 as iio
import numpy as np
import pytest

import freeform_reconfig
from freeform_reconfig.render import COLOURS, Renderer, fixed_bounds, record_episode


def _rgb(hex_colour):
    return np.array([int(hex_colour[k : k + 2], 16) for k in (1, 3, 5)])


def _has_colour(frame, hex_colour, tolerance=3):
    return bool((np.abs(frame.astype(int) - _rgb(hex_colour)).max(axis=-1) <= tolerance).any())


def test_rgb_array_frame_colours_modules_by_state():
    env = freeform_reconfig.parallel_env(pair="line_to_hook", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert _has_colour(frame, COLOURS["done"]) and _has_colour(frame, COLOURS["idle"])
    assert not _has_colour(frame, COLOURS["moving"])
    env.step({"module_11": np.array([-1.0, 1.0, 1.0])})
    assert _has_colour(env.render(), COLOURS["moving"])


def test_no_render_mode_renders_nothing():
    env = freeform_reconfig.parallel_env()
    env.reset(seed=0)
    assert env.render() is None


def test_record_episode_writes_a_gif_of_the_whole_episode(tmp_path):
    env = freeform_reconfig.parallel_env(pair="line_to_hook", render_mode="rgb_array")
    metrics = record_episode(env, tmp_path / "episode.gif", seed=0)
    frames = iio.imread(tmp_path / "episode.gif", index=None)
    assert len(frames) == metrics["reconfiguration_time"] + 1  # the start and every step
    assert metrics["success"] == 1.0


def test_record_episode_needs_rgb_array():
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        record_episode(freeform_reconfig.parallel_env(), "x.gif")


def test_fixed_bounds_keep_one_camera_while_modules_move():
    env = freeform_reconfig.parallel_env(pair="line_to_hook", render_mode="rgb_array")
    env.reset(seed=0)
    bounds = fixed_bounds(env)
    fixed, fitted = Renderer(bounds), Renderer()
    for _ in range(8):
        fixed.draw(env)
        fitted.draw(env)
        (x_low, y_low), (x_high, y_high) = bounds
        assert fixed.axes.get_xlim() == (x_low, x_high)
        assert fixed.axes.get_ylim() == (y_low, y_high)
        env.step({"module_11": np.array([-1.0, 1.0, 1.0])})
    # the fitted view keeps the smaller margin around what it draws
    assert fitted.axes.get_xlim() != fixed.axes.get_xlim()


def test_record_episode_with_a_fixed_camera_and_a_caption(tmp_path):
    env = freeform_reconfig.parallel_env(pair="line_to_hook", render_mode="rgb_array")
    captions = []

    def caption(env):
        captions.append(env.steps)
        return f"step {env.steps} of the caption"

    metrics = record_episode(
        env, tmp_path / "fixed.gif", seed=0, fixed_camera=True, caption=caption
    )
    frames = iio.imread(tmp_path / "fixed.gif", index=None)
    assert len(frames) == metrics["reconfiguration_time"] + 1 == len(captions)
    assert captions == list(range(len(frames)))
