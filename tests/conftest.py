"""Shared fixtures: a few short, hand-checkable reference trajectories.

All trajectories are synchronised minimum-jerk (quintic) rest-to-rest moves from the neutral pose
along DIRECTION (every joint moves by the same amplitude; W1 moves down so the fast move stays
inside its limit), sampled at the 20 Hz policy rate.
"""

from __future__ import annotations

import numpy as np
import pytest

from srcp_jax import baxter_facts as bf

DT = 0.05
DIRECTION = np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0])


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
