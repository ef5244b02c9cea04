"""The physics-fitted simulator as a robot: the nominal-structure arm with given (fitted)
parameters and command latency under the vendor ID controller, on CPU MuJoCo.

`PhysicsSim` is what `srcp_jax.physics_fit` fits (see its docstring for the model, the reset, the
precomputed controller terms `make_plan` / `hold_plan` and the open-loop / one-step rollouts), and
a `robots.Robot`: `reset(q0)`, `step(q_f, qd_f)` -> `Reading`. Deterministic: no encoder noise
and no safety layer (`robots.SafeSimRobot` adds the real robot's).
"""

from __future__ import annotations

from typing import Optional

import mujoco
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import controller as ctl
from srcp_jax import model as model_lib
from srcp_jax.robots.base import Reading


class _Nominal:
    """One nominal rigid model per (gripper, timestep), shared by all plans (it does not depend on
    the fitted parameters: the vendor's ID model is URDF-only)."""

    _cache: dict = {}

    @classmethod
    def get(cls, params: model_lib.ArmParams) -> ctl.NominalDynamicsCPU:
        key = (params.gripper, params.timestep)
        if key not in cls._cache:
            cls._cache[key] = ctl.NominalDynamicsCPU(params)
        return cls._cache[key]


def _clip_command(q_f, qd_f):
    """The robot's hardware-side clip (real_robot.RealRobot.step)."""
    return np.clip(q_f, bf.Q_LOWER, bf.Q_UPPER), np.clip(qd_f, -bf.QD_LIMIT, bf.QD_LIMIT)


def make_plan(q0, q_cmd, qd_cmd, latency_steps: int, controller: ctl.ControllerConfig = ctl.ControllerConfig(),
              params: model_lib.ArmParams = model_lib.ArmParams()) -> np.ndarray:
    """Per-segment controller terms for commanded points q_cmd (S, 7) sent after a reset at q0:
    base (S, substeps, 7) = ff + Kp q_i + Kd qd_i, so that tau = clip(base - Kp q - Kd qd)."""
    cfg, nominal = controller, _Nominal.get(params)
    q0 = np.asarray(q0, float)
    q_f, qd_f = _clip_command(np.atleast_2d(q_cmd), np.atleast_2d(qd_cmd))
    z = np.zeros(7)
    kp, kd = np.asarray(cfg.kp), np.asarray(cfg.kd)
    prev = (q0, z, q0, z)
    out = np.empty((q_f.shape[0], cfg.substeps, 7))
    for t in range(q_f.shape[0]):
        seg = (prev[2], prev[3], q_f[t], qd_f[t])
        q_i, qd_i, qdd_i = ctl.segment_reference(cfg, prev, seg, int(latency_steps))
        ff = ctl.feedforward_cpu(cfg, nominal, q_i, qd_i, qdd_i)
        out[t] = ff + kp * q_i + kd * qd_i
        prev = seg
    return out


def hold_plan(q0, controller: ctl.ControllerConfig = ctl.ControllerConfig(),
              params: model_lib.ArmParams = model_lib.ArmParams()) -> np.ndarray:
    """(substeps, 7) base of one segment holding q0 at rest (the reset's settle; any latency)."""
    return make_plan(q0, np.asarray(q0, float)[None], np.zeros((1, 7)), 0, controller, params)[0]


class PhysicsSim:
    """The nominal-structure arm with given parameters and latency under the vendor ID controller
    (module docstring). Deterministic: no encoder noise, no safety layer."""

    def __init__(self, params: model_lib.ArmParams = model_lib.ArmParams(), latency_steps: int = 0,
                 controller: ctl.ControllerConfig = ctl.ControllerConfig(), settle_s: float = 0.3):
        if controller.kind != "id":
            raise ValueError("PhysicsSim runs the vendor ID controller (kind='id')")
        if not 0 <= int(latency_steps) <= controller.substeps:
            raise ValueError(f"latency_steps must be in [0, {controller.substeps}], got {latency_steps}")
        self.params, self.controller, self.latency_steps = params, controller, int(latency_steps)
        self.settle_steps = int(round(settle_s / controller.ref_dt))
        m = model_lib.load_model_from_xml(model_lib.build_mjcf(params, construction="rotor"), "physics-fit model")
        m.actuator_ctrlrange[:] = np.stack([-np.asarray(controller.effort_limit), np.asarray(controller.effort_limit)], -1)
        self.m, self.d = m, mujoco.MjData(m)
        self.idx = model_lib.arm_index(m)
        idx = self.idx
        # rotor construction: dofs interleaved (motor_j, link_j); use views, no fancy-index copies
        if not (np.array_equal(idx.motor_qpos, np.arange(0, 14, 2)) and np.array_equal(idx.link_qpos, np.arange(1, 14, 2))
                and np.array_equal(idx.motor_dof, idx.motor_qpos) and np.array_equal(idx.link_dof, idx.link_qpos)
                and np.array_equal(idx.actuator, np.arange(7))):
            raise RuntimeError("unexpected joint layout of the rotor construction")
        d = self.d
        qp, qv, fa = d.qpos.reshape(7, 2), d.qvel.reshape(7, 2), d.qfrc_applied.reshape(7, 2)
        self._qm, self._ql, self._vm, self._vl, self._fa = qp[:, 0], qp[:, 1], qv[:, 0], qv[:, 1], fa[:, 0]
        assert np.shares_memory(self._ql, d.qpos) and np.shares_memory(self._fa, d.qfrc_applied)
        self.n_phys = max(1, int(round(controller.inner_dt / m.opt.timestep)))
        self._s1 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "left_s1")
        self._seg = None
        self._t = 0.0

    # ------------------------------------------------------------------ core
    def _run_segment(self, base: np.ndarray):
        cfg, m, d = self.controller, self.m, self.d
        kp, kd = np.asarray(cfg.kp), np.asarray(cfg.kd)
        lim = np.asarray(cfg.effort_limit)
        nlim, nfc, inv_eps = -lim, -np.asarray(self.params.motor_coulomb), 1.0 / self.params.coulomb_vel_eps
        ql, vl, vm, fa, ctrl = self._ql, self._vl, self._vm, self._fa, d.ctrl
        mx, mn, tanh, step = np.maximum, np.minimum, np.tanh, mujoco.mj_step
        for k in range(base.shape[0]):
            ctrl[:] = mx(mn(base[k] - kp * ql - kd * vl, lim), nlim)
            for _ in range(self.n_phys):
                fa[:] = nfc * tanh(vm * inv_eps)
                step(m, d)

    def _equilibrium(self, q0):
        m, d, idx = self.m, self.d, self.idx
        mujoco.mj_resetData(m, d)
        d.qpos[:] = model_lib.static_equilibrium(m, idx, q0, np.zeros(7))
        mujoco.mj_forward(m, d)
        grav = d.qfrc_bias[idx.link_dof].copy()
        spring = np.zeros(7)
        spring[1] = -m.jnt_stiffness[self._s1] * (q0[1] - m.qpos_spring[idx.link_qpos[1]])
        d.qpos[:] = model_lib.static_equilibrium(m, idx, q0, grav - spring)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)

    def link_state(self) -> np.ndarray:
        return np.concatenate([self._ql, self._vl])

    def rollout(self, q0, plan: np.ndarray, hold: np.ndarray, obs: Optional[np.ndarray] = None) -> np.ndarray:
        """Reset at q0 (equilibrium + settle with `hold`), then one segment per row of `plan`
        (S, substeps, 7). obs None: open loop. obs (S, 14) = recorded readings p_o(0..S-1): one-step
        mode (module docstring). Returns the predicted link state after each segment (S, 14);
        NaN from the first non-finite state on."""
        q0 = np.asarray(q0, float)
        self._equilibrium(q0)
        for _ in range(self.settle_steps):
            self._run_segment(hold)
        S = plan.shape[0]
        out = np.full((S, 14), np.nan)
        ql, vl, qm, vm = self._ql, self._vl, self._qm, self._vm
        for t in range(S):
            if obs is not None:
                dq, dv = qm - ql, vm - vl
                ql[:] = obs[t, :7]
                vl[:] = obs[t, 7:]
                qm[:] = ql + dq
                vm[:] = vl + dv
            self._run_segment(plan[t])
            if not (np.all(np.isfinite(ql)) and np.all(np.isfinite(vl))):
                break
            out[t, :7], out[t, 7:] = ql, vl
        return out

    # ------------------------------------------------------------------ robot interface
    @property
    def dt(self) -> float:
        return self.controller.ref_dt

    def reset(self, q0, settle_s: Optional[float] = None):
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (7,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"reset expects 7 finite joint positions, got {q0}")
        self._equilibrium(q0)
        n = self.settle_steps if settle_s is None else int(round(settle_s / self.dt))
        hold = hold_plan(q0, self.controller, self.params)
        for _ in range(n):
            self._run_segment(hold)
        z = np.zeros(7)
        self._seg = (q0, z, q0, z)
        self._t = 0.0
        return Reading(self._ql.copy(), self._vl.copy(), t=0.0)

    def step(self, q_f, qd_f):
        if self._seg is None:
            raise RuntimeError("call reset() first")
        q_f, qd_f = _clip_command(np.asarray(q_f, float), np.asarray(qd_f, float))
        cfg = self.controller
        prev = self._seg
        seg = (prev[2], prev[3], q_f, qd_f)
        q_i, qd_i, qdd_i = ctl.segment_reference(cfg, prev, seg, self.latency_steps)
        ff = ctl.feedforward_cpu(cfg, _Nominal.get(self.params), q_i, qd_i, qdd_i)
        self._run_segment(ff + np.asarray(cfg.kp) * q_i + np.asarray(cfg.kd) * qd_i)
        self._seg = seg
        self._t += self.dt
        ok = bool(np.all(np.isfinite(self.d.qpos)))
        return Reading(self._ql.copy(), self._vl.copy(), aborted=not ok,
                       abort_reason="" if ok else "simulation diverged", t=self._t)

    def true_state(self):
        return self._ql.copy(), self._vl.copy()
