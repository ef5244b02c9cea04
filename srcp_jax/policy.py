"""A reference-correction policy that a hardware driver could call.

`ReferenceCorrector` wraps the trained actor and the one MDP definition (`srcp_jax.mdp`): given
the encoder reading at step t and the reference trajectory it builds the state s(t), takes the
policy's mode (inference) or a sample, filters/bounds/clips it, and returns the corrected reference
point (q_f(t+1), q̇_f(t+1)) to send. One jitted call per 20 Hz step on the CPU.

    corr = ReferenceCorrector(actor_params, sac_cfg, mdp_cfg)
    log = evaluation.run_reference(robot, q_ref, qd_ref, corrector=corr)
"""

from __future__ import annotations

import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import mdp
from srcp_jax.agents import sac


def _make_step(sac_cfg: sac.SACConfig, mdp_cfg: mdp.MDPConfig, deterministic: bool):
    @jax.jit
    def step(actor_params, hist, carry, p_o, a_prev, first, q_ref, qd_ref, length, t, rng):
        hist = jax.lax.cond(first, lambda: mdp.history_init(p_o), lambda: mdp.history_push(hist, p_o, a_prev))
        p_r_t, p_r1, p_r2 = mdp.reference_window(q_ref, qd_ref, length, t)
        obs = mdp.make_obs(mdp_cfg, hist, p_r_t, p_r1, p_r2)
        u = sac.act(actor_params, obs, rng, deterministic=deterministic, cfg=sac_cfg)
        carry, q_f, qd_f, a_applied, info = mdp.apply_action(mdp_cfg, carry, u, p_r1[:7], p_r1[7:])
        return hist, carry, obs, u, q_f, qd_f, a_applied

    return step


class ReferenceCorrector:
    """Stateful per-episode wrapper; `__call__(t, reading, q_ref, qd_ref) -> (q_f, qd_f)`."""

    def __init__(self, actor_params, sac_cfg: sac.SACConfig, mdp_cfg: mdp.MDPConfig,
                 deterministic: bool = True, seed: int = 0):
        self.actor_params = actor_params
        self.sac_cfg, self.mdp_cfg = sac_cfg, mdp_cfg
        self.deterministic = deterministic
        self._step = _make_step(sac_cfg, mdp_cfg, deterministic)
        self._rng = jax.random.PRNGKey(seed)
        self.latencies_s: list[float] = []
        self.trace: list[dict] = []
        self._hist = mdp.history_init(jnp.zeros(14, jnp.float32))
        self._carry = None
        self._a = jnp.zeros(14, jnp.float32)
        self._ref = None

    def __call__(self, t: int, reading, q_ref: np.ndarray, qd_ref: np.ndarray):
        t0 = time.perf_counter()
        first = t == 0
        if first:
            self._ref = (jnp.asarray(q_ref, jnp.float32), jnp.asarray(qd_ref, jnp.float32),
                         jnp.int32(q_ref.shape[0]))
            self._carry = mdp.carry_init(self.mdp_cfg, self._ref[0][0], self._ref[1][0])
            self._a = jnp.zeros(14, jnp.float32)
        q, qd = np.asarray(reading.q, np.float32), np.asarray(reading.qd, np.float32)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            # a missing encoder reading: hold the last observation (the state stays finite)
            q, qd = np.asarray(self._hist.p_o[2, :7]), np.asarray(self._hist.p_o[2, 7:])
        p_o = jnp.concatenate([jnp.asarray(q), jnp.asarray(qd)])
        self._rng, k = jax.random.split(self._rng)
        self._hist, self._carry, obs, u, q_f, qd_f, self._a = self._step(
            self.actor_params, self._hist, self._carry, p_o, self._a, jnp.bool_(first), *self._ref,
            jnp.int32(t), k)
        q_f, qd_f = np.asarray(q_f, np.float64), np.asarray(qd_f, np.float64)
        self.latencies_s.append(time.perf_counter() - t0)
        return q_f, qd_f
