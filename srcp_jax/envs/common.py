"""Pieces shared by every env backend: auto-reset (a fresh trajectory at every reset, never a
cached first state) and the on-device trajectory bank."""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
