"""A simulator behind the real robot's safety layer (path tolerance, joint limits, `safe_stop`)."""

from __future__ import annotations

import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax.robots.base import Reading


class SafeSimRobot:
    """A simulator with the robot interface (`reset`, `step` -> Reading) behind the real robot's
    safety layer: path-tolerance and joint-limit aborts on the simulated link state, `safe_stop`.
    Used for the physics-fitted coarse simulator (`physics_fit.PhysicsSim`) as a pretraining robot."""

    def __init__(self, sim, path_tolerance: float = 0.35, limit_margin: float = 0.02):
        self.sim = sim
        self.path_tolerance, self.limit_margin = path_tolerance, limit_margin
        self._stopped = True

    def reset(self, q0):
        rd = self.sim.reset(q0)
        self._stopped = False
        return rd

    def step(self, q_f, qd_f):
        if self._stopped:
            raise RuntimeError("simulated robot is stopped; call reset() first")
        q_c = np.clip(np.asarray(q_f, np.float64), bf.Q_LOWER, bf.Q_UPPER)
        rd = self.sim.step(q_f, qd_f)
        if rd.aborted:
            self._stopped = True
            return rd
        err = np.abs(rd.q - q_c)
        if np.any(err > self.path_tolerance):
            self._stopped = True
            return Reading(rd.q, rd.qd, True, f"path tolerance: error {err.max():.3f} rad", rd.t)
        if np.any((rd.q < bf.Q_LOWER - self.limit_margin) | (rd.q > bf.Q_UPPER + self.limit_margin)):
            self._stopped = True
            return Reading(rd.q, rd.qd, True, "joint limit", rd.t)
        return rd

    def safe_stop(self):
        self._stopped = True
