"""A robot whose hand payload changes between episodes: before each `reset` the operator hangs a
new mass U(lo, hi) kg in the hand. A training-protocol option beyond the paper (which trains at
0 kg); a policy trained this way has seen payloads, so its payload rows are not "unseen"."""

from __future__ import annotations

from typing import Callable

import numpy as np

from srcp_jax.robots.base import Reading, Robot


class RandomPayloadRobot:
    """`make_robot(payload_kg, k)` builds the robot for the k-th reset (the same hidden arm, another
    payload); reset k draws its payload from `default_rng([seed, k])`, so the payload stream is
    reproducible (it restarts with a new instance, e.g. on resume). `payloads` lists them."""

    def __init__(self, make_robot: Callable[[float, int], Robot], low: float, high: float, seed: int = 0):
        if not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
            raise ValueError(f"payload range must satisfy 0 <= low <= high (finite, kg), got ({low}, {high})")
        self._make, self.low, self.high, self.seed = make_robot, float(low), float(high), int(seed)
        self.payloads: list[float] = []
        self.robot = make_robot(self.low, -1)  # before the first reset (dt and friends)

    def reset(self, q0) -> Reading:
        k = len(self.payloads)
        kg = float(np.random.default_rng([self.seed, k]).uniform(self.low, self.high))
        self.robot = self._make(kg, k)
        self.payloads.append(kg)
        return self.robot.reset(q0)

    def step(self, q_f, qd_f) -> Reading:
        return self.robot.step(q_f, qd_f)

    def safe_stop(self) -> None:
        self.robot.safe_stop()

    def __getattr__(self, name):  # dt, physics_steps, ... of the current robot
        if name == "robot":
            raise AttributeError(name)
        return getattr(self.robot, name)
