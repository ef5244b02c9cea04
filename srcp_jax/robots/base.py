"""The robot contract: what the online loop (`srcp_jax.training.online`), `evaluation.run_reference`
and the ILC / PI baselines drive as hardware.

    reset(q0) -> Reading         move to q0 and settle; the first encoder reading
    step(q_f, qd_f) -> Reading   send one corrected 20 Hz reference point, read the encoders
    safe_stop()                  stop (after a fault); commands are refused until `reset`

`Reading` (link-side q, q̇, the safety layer's abort flag and reason, robot time) is the one the
CPU real robot (`srcp_jax.real_robot`) defines. A robot's hidden parameters are never part of
the contract.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from srcp_jax.real_robot import Reading

__all__ = ["Reading", "Robot"]


@runtime_checkable
class Robot(Protocol):
    """Anything with the robot interface (module docstring)."""

    def reset(self, q0: np.ndarray) -> Reading: ...

    def step(self, q_f: np.ndarray, qd_f: np.ndarray) -> Reading: ...

    def safe_stop(self) -> None: ...
