"""Offscreen rendering (srcp_jax.render): a few real frames, the GIF, and the no-backend error.

These tests need a working offscreen OpenGL library (Mesa's EGL or OSMesa; .ci/run installs
OSMesa). Without one they fail with `RenderBackendError` naming what to install: they never skip.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from PIL import Image

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation as ev
from srcp_jax import real_robot as rr
from srcp_jax import render

W, H = 96, 72


@pytest.fixture(scope="module")
def episode(short_traj):
    """The first 3 points of the short trajectory, run on the real robot (baseline)."""
    q, qd = short_traj
    return ev.run_reference(rr.RealRobot(hidden_seed=0), q[:3], qd[:3])


@pytest.mark.slow
def test_frames_and_gif(episode, tmp_path):
    moved = dataclasses.replace(episode, q_obs=episode.q_obs + np.array([0.4, -0.3, 0.3, 0.4, 0.0, 0.3, 0.0]))
    path = tmp_path / "sub" / "tracking.gif"
    res = render.render_episodes({"baseline": episode, "moved": moved}, str(path), fps=20, width=W, height=H)
    frames = res["frames"]
    assert res["backend"] in ("egl", "osmesa", "glfw")
    assert frames.shape == (3, H, 2 * W, 3) and frames.dtype == np.uint8
    for f in frames:
        for panel in (f[:, :W], f[:, W:]):
            assert len(np.unique(panel.reshape(-1, 3), axis=0)) > 20  # not one flat colour
    # a different arm pose is a different picture (below the labels)
    assert np.mean(np.any(frames[0, H // 2:, :W] != frames[0, H // 2:, W:], axis=-1)) > 0.01
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (2 * W, H) and im.n_frames == 3
        assert im.info.get("duration") == 50  # 20 Hz points played in real time
    assert res["n_frames"] == 3 and res["bytes"] == path.stat().st_size and res["mp4"] is None


def test_two_configurations_differ_and_same_repeats():
    with render.ArmRenderer(W, H) as ar:
        a = ar.render(bf.NEUTRAL_Q)
        b = ar.render(bf.NEUTRAL_Q + np.array([0.6, -0.4, 0.0, 0.5, 0.0, 0.0, 0.0]))
        a2 = ar.render(bf.NEUTRAL_Q)
    assert a.shape == (H, W, 3) and a.dtype == np.uint8
    assert a.std() > 5.0 and len(np.unique(a.reshape(-1, 3), axis=0)) > 20
    np.testing.assert_array_equal(a, a2)
    assert np.mean(np.any(a != b, axis=-1)) > 0.02


def test_arrays_input_and_stride():
    q = np.linspace(bf.NEUTRAL_Q, bf.NEUTRAL_Q + 0.3, 5)
    frames = render.render_frames([q, q[::-1]], width=W, height=H, stride=2, reference=q)
    assert frames.shape == (3, H, 2 * W, 3)


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match=r"\(T, 7\)"):
        render.render_frames({"x": np.zeros((4, 6))}, width=W, height=H)
    with pytest.raises(ValueError, match="no episodes"):
        render.render_frames({}, width=W, height=H)
    with pytest.raises(ValueError, match="unsupported"):
        render.write_animation(np.zeros((1, 4, 4, 3), np.uint8), str(tmp_path / "x.avi"))
    with pytest.raises(ValueError, match="unknown camera"):
        render.ArmRenderer(W, H, camera={"zoom": 2})


def test_no_backend_error_names_what_to_install(monkeypatch):
    monkeypatch.setattr(render, "_backend", None)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(render, "_probe", lambda name, timeout=120.0: f"{name} library not found")
    with pytest.raises(render.RenderBackendError) as e:
        render.gl_backend()
    msg = str(e.value)
    assert "egl: egl library not found" in msg and "osmesa: osmesa library not found" in msg
    assert "libosmesa6" in msg and "libegl1" in msg
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(render.RenderBackendError, match="MUJOCO_GL"):
        render.gl_backend()
