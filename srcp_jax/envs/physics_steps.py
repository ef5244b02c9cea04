"""The physics-step dispatcher: which one-step function advances the MJX env's physics.

'lean' (`envs/lean_step.py`: mjx.step without the stages the arm model leaves empty), 'tree'
(`envs/tree_step.py`: the same physics unrolled body by body), 'mjx' (`mjx.step` itself), and
'auto', resolved once by whoever builds the env (`envs.registry.resolve_physics_step`, or
`MJXEnv` for a direct construction) through `default_physics_step`. Kept apart from the steps it
dispatches to so that neither step module imports the other's dispatcher.
"""

from __future__ import annotations

from typing import Optional

import jax
import mujoco
from mujoco import mjx

from srcp_jax.envs import lean_step as _lean
from srcp_jax.envs import tree_step as _tree
from srcp_jax.precision import full_precision

PHYSICS_STEPS = ("lean", "mjx", "tree")


def default_physics_step(backend: Optional[str] = None) -> str:
    """The physics step 'auto' resolves to: 'tree' on accelerators (4.2x 'lean' in the full env on
    an H100, benchmarks/results/env_throughput.json), 'lean' on CPU, where the tree step's unrolled
    program compiles 7-11 s longer and runs the full env 0.65-0.70x as fast (128 envs, 2-core CPU;
    benchmarks/results/env_throughput_cpu_tree.json)."""
    return "lean" if (backend or jax.default_backend()) == "cpu" else "tree"


def resolve_physics_step(name: Optional[str]) -> str:
    """None or 'auto' -> `default_physics_step()` on this process's backend; a named step is
    checked and returned as it is."""
    if name in (None, "auto"):
        return default_physics_step()
    if name not in PHYSICS_STEPS:
        raise ValueError(f"physics step must be one of {PHYSICS_STEPS} or 'auto', got {name!r}")
    return name


def physics_step_fn(name: str, m: mujoco.MjModel):
    """'lean' (checked against `m`), 'tree' (`envs/tree_step.py`, checked and built from `m`) or
    'mjx' -> step(m_mjx, d) -> d, traced with full-float32 matmuls (`precision.full_precision`)."""
    if name == "mjx":
        return full_precision(mjx.step)
    if name == "tree":
        return full_precision(_tree.make_tree_step(m))
    if name == "lean":
        _lean.check_lean_model(m)
        return full_precision(_lean.lean_step)
    raise ValueError(f"physics step must be one of {PHYSICS_STEPS}, got {name!r}")
