"""Shared fixtures: a few short, hand-checkable reference trajectories.

All trajectories are synchronised minimum-jerk (quintic) rest-to-rest moves from the neutral pose
along DIRECTION (every joint moves by the same amplitude; W1 moves down so the fast move stays
inside its limit), sampled at the 20 Hz policy rate.
"""

from __future__ import annotations

import gc
import os
import shutil
import sys
import tempfile

import numpy as np
import pytest

# One persistent XLA compilation cache per test session, shared by pytest-xdist workers and by the
# subprocesses the CLI tests start (they inherit the environment): a program that several tests (or
# processes) build identically is compiled once. Set before jax is imported; a cache directory the
# user already chose (JAX_COMPILATION_CACHE_DIR) is kept and never deleted.
_CACHE_CREATED = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE_CREATED = tempfile.mkdtemp(prefix="srcp_jax_test_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE_CREATED
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

from srcp_jax import baxter_facts as bf

DT = 0.05
DIRECTION = np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0])


def mujoco_rollout(m, qpos, qvel, ctrl, qfrc_applied, steps: int):
    """MuJoCo C (float64) from the given state and inputs after `steps` mj_step calls: the
    reference the JAX physics steps (lean, tree) are checked against."""
    import mujoco

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:], d.qfrc_applied[:] = qpos, qvel, ctrl, qfrc_applied
    mujoco.mj_step(m, d, steps)
    return d


def min_jerk(q0, q1, duration: float, dt: float = DT):
    """(q, qd) of shape (round(duration/dt) + 1, 7): q0 -> q1 in `duration` s, at rest at both ends."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    n = int(round(duration / dt)) + 1
    tau = np.linspace(0.0, 1.0, n)[:, None]
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    return q0 + s * (q1 - q0), ds * (q1 - q0)


def neutral_move(amplitude: float, duration: float):
    q0 = bf.NEUTRAL_Q.copy()
    return min_jerk(q0, q0 + amplitude * DIRECTION, duration)


@pytest.fixture(scope="session")
def slow_traj():
    """0.3 rad on every joint in 4 s (81 points; peak 0.14 rad/s, 0.11 rad/s^2)."""
    return neutral_move(0.3, 4.0)


@pytest.fixture(scope="session")
def fast_traj():
    """1.0 rad on every joint in 1.2 s (25 points; peak 1.56 rad/s, 4.0 rad/s^2: beyond the
    URDF velocity and MoveIt acceleration limits on purpose, the robot clips the velocity)."""
    return neutral_move(1.0, 1.2)


@pytest.fixture(scope="session")
def short_traj():
    """12 points (0.55 s), 0.1 rad on every joint: the MJX parity trajectory."""
    return neutral_move(0.1, 0.55)


def pytest_unconfigure(config):
    if _CACHE_CREATED is not None:  # this process made it (xdist workers inherit the variable)
        shutil.rmtree(_CACHE_CREATED, ignore_errors=True)


# The longest files (measured with --durations, one file at a time, on a loaded 2-core machine) are
# collected first, so that with `-n 2 --dist loadfile` neither worker is left with a long file at the
# end; the rest keep pytest's order. test_distributed.py first: its four subprocesses use both cores
# anyway. The order holds within the fast lane (`-m "not slow"`) too: deselection keeps it.
_LONGEST_FIRST = ("test_distributed.py", "test_pretrain.py", "test_tree_step.py", "test_agent.py",
                  "test_online.py", "test_reproduce.py", "test_cli_errors.py", "test_coarse_sim.py",
                  "test_mjx_env.py", "test_checkpoint.py", "test_trajectories.py", "test_probe.py",
                  "test_options.py", "test_replay.py", "test_lean_step.py", "test_kinematics.py",
                  "test_notebooks.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(it.path.name, len(rank)))  # stable: order within a file kept


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs():
    """After each test file, drop jax's in-memory compiled programs, so that a worker's memory stays
    bounded by one file's programs (a later file that needs one again reads it from the persistent
    cache instead of recompiling)."""
    yield
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
    gc.collect()
