"""Pieces shared by every env backend: auto-reset (a fresh trajectory at every reset, never a
cached first state) and the on-device trajectory bank."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from srcp_jax import mdp


def step_autoreset(env, state, u):
    """env.step, then env.reset (fresh trajectory) where the episode ended. Returns
    (finished_step_state, continue_state): the first holds obs/reward/flags of the step just taken
    (its obs is the true last observation, for bootstrapping truncated transitions), the second
    the state to continue from."""
    nxt = env.step(state, u)
    done = nxt.terminal | nxt.truncated
    rng, k = jax.random.split(nxt.rng)
    fresh = env.reset(k)
    cont = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, nxt.replace(rng=rng))
    return nxt, cont


def device_bank(bank_q, bank_qd, bank_len):
    """Validate a padded trajectory bank ((N, T, 7) positions and velocities, (N,) lengths) and put
    it on the device as float32 / int32. Shared by every env backend."""
    import numpy as np

    bank_q = np.asarray(bank_q, np.float32)
    if bank_q.ndim != 3 or bank_q.shape[-1] != 7 or bank_qd is None or np.shape(bank_qd) != bank_q.shape:
        raise ValueError(f"trajectory bank must be (N, T, 7) positions and velocities, got {bank_q.shape}")
    bank_len = np.asarray(bank_len, np.int32)
    if bank_len.shape != (bank_q.shape[0],) or bank_len.min() < 3 or bank_len.max() > bank_q.shape[1]:
        raise ValueError("bank_len must be (N,) with 3 <= length <= T_max")
    return jnp.asarray(bank_q), jnp.asarray(np.asarray(bank_qd, np.float32)), jnp.asarray(bank_len)


def bank_window(env, traj, t):
    """p_r(t), p_r(t+1), p_r(t+2) of bank trajectory `traj` (mdp.reference_window)."""
    return mdp.reference_window(env.bank_q[traj], env.bank_qd[traj], env.bank_len[traj], t)


def encoder_noise(rng, q, qd, sigma_q, sigma_qd):
    """Gaussian encoder noise on a reading (returned unchanged when both sigmas are python 0.0)."""
    if isinstance(sigma_q, float) and isinstance(sigma_qd, float) and sigma_q == 0.0 and sigma_qd == 0.0:
        return q, qd
    k1, k2 = jax.random.split(rng)
    return q + sigma_q * jax.random.normal(k1, (7,)), qd + sigma_qd * jax.random.normal(k2, (7,))


def episode_start(cfg: mdp.MDPConfig, q_obs, qd_obs, p_r0, p_r1, p_r2):
    """The MDP side of every reset: (history from the first reading, control carry at p_r(0),
    state s(0), all-zero step metrics)."""
    hist = mdp.history_init(jnp.concatenate([q_obs, qd_obs]))
    carry = mdp.carry_init(cfg, p_r0[:7], p_r0[7:])
    obs = mdp.make_obs(cfg, hist, p_r0, p_r1, p_r2)
    z7 = jnp.zeros(7, jnp.float32)
    metrics = {"e_q": jnp.float32(0.0), "e_v": jnp.float32(0.0), "abs_err_q": z7, "abs_err_v": z7,
               "abort_reason": jnp.int32(0), "clipped": jnp.float32(0.0)}
    return hist, carry, obs, metrics
