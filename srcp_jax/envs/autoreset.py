"""Auto-reset shared by every env backend (a fresh trajectory at every reset, never a cached
first state)."""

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
