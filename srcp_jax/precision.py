"""Full-float32 matmuls for the physics, the controller and the kinematics on every backend."""

from __future__ import annotations

import functools

import jax


def full_precision(fn):
    """Trace `fn` with every matmul at float32 precision (`jax.default_matmul_precision('highest')`;
    the precision is fixed on each dot when it is traced, so this holds inside any outer jit).

    On GPUs JAX's default precision lets float32 matmuls run as TF32 (10-bit mantissa). For the
    physics and the vendor controller's feed-forward this is not a rounding detail: on an H100
    the MJX env (lean step) drifted 4.3e-2 (scaled observation units) from the CPU robot over the
    parity test's episode, against the 1e-3 tolerance; with JAX_DEFAULT_MATMUL_PRECISION=highest
    (what this sets) it passed, and with the env wrapped in this (cd956bb) it passed with the
    tree step. Applied where those matmuls are written: every physics step
    (`envs.physics_steps.physics_step_fn`), the feed-forward's rigid-body ID (`rigid_id.inverse`) and
    the trajectory generator's IK (`kinematics.ik`). Network matmuls (agent, learned dynamics) are
    not wrapped."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped
