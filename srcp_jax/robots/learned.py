"""The learned coarse simulator (`srcp_jax.coarse_sim`) as a robot, so the online loop runs the
paper's informed-initialisation protocol on it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax.robots.base import Reading


class LearnedRobot:
    """The neural coarse simulator behind the robot interface, so the online loop runs the
    paper's informed initialisation protocol on it (one episode per trajectory, replay ratio 1).
    Same reset (settle at [q_r(0), 0] for `settle_steps`), same safety abort (path tolerance,
    limits, non-finite) as `envs.learned_env.LearnedEnv`."""

    def __init__(self, model, settle_steps: int = 6, path_tolerance: float = 0.35, limit_margin: float = 0.02):
        self.model = model
        self.settle_steps = settle_steps
        self.path_tolerance, self.limit_margin = path_tolerance, limit_margin
        self._pred = jax.jit(model.predict)
        self._p = None
        self._stopped = True
        self._t = 0.0

    def reset(self, q0):
        q0 = np.asarray(q0, np.float64)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"reset expects 7 finite joint positions, got {q0}")
        p = np.concatenate([q0, np.zeros(7)]).astype(np.float32)
        hold = p.copy()
        for _ in range(self.settle_steps):
            p = np.asarray(self._pred(jnp.asarray(p), jnp.asarray(hold)))
        self._p, self._stopped, self._t = p, False, 0.0
        return Reading(p[:7].astype(np.float64), p[7:].astype(np.float64), t=0.0)

    def step(self, q_f, qd_f):
        if self._stopped:
            raise RuntimeError("learned robot is stopped; call reset() first")
        q_f = np.clip(np.asarray(q_f, np.float64), bf.Q_LOWER, bf.Q_UPPER)
        qd_f = np.clip(np.asarray(qd_f, np.float64), -bf.QD_LIMIT, bf.QD_LIMIT)
        f = np.concatenate([q_f, qd_f]).astype(np.float32)
        p = np.asarray(self._pred(jnp.asarray(self._p), jnp.asarray(f)))
        self._t += 0.05
        q, qd = p[:7].astype(np.float64), p[7:].astype(np.float64)
        if not np.all(np.isfinite(p)):
            self._stopped = True
            return Reading(self._p[:7].astype(np.float64), self._p[7:].astype(np.float64), True, "prediction diverged", self._t)
        self._p = p
        if np.any(np.abs(q - q_f) > self.path_tolerance):
            self._stopped = True
            return Reading(q, qd, True, "path tolerance", self._t)
        if np.any((q < bf.Q_LOWER - self.limit_margin) | (q > bf.Q_UPPER + self.limit_margin)):
            self._stopped = True
            return Reading(q, qd, True, "joint limit", self._t)
        return Reading(q, qd, t=self._t)

    def safe_stop(self):
        self._stopped = True
