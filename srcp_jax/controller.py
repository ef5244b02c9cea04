"""The vendor inner-loop controllers (Baxter Joint Trajectory Action Server, `position_w_id`).

The controller receives 20 Hz reference points (q, qd), interpolates between consecutive points
with a cubic Hermite spline at the 1 kHz inner rate and commands, at every inner step k,

    ID  (default):  tau = ID_nominal(q_i, qd_i, qdd_i) - tau_s1_est(q_i) + Kp (q_i - q) + Kd (qd_i - qd)
    position PD:    tau = G_nominal(q) - tau_s1_est(q) + Kp (q_i - q) - Kd qd
    velocity PD:    tau = G_nominal(q) - tau_s1_est(q) + Kv (qd_i + Kpv (q_i - q) - qd)

saturated at the effort limits, where (q, qd) are the link-side encoder readings, ID_nominal is
the inverse dynamics of the *nominal rigid* model and tau_s1_est is the vendor's own (imperfect)
estimate of the S1 gravity-assist spring (Baxter's "internal spring model"). The feed-forward is
recomputed every `ff_period` inner steps (zero-order hold in between), identically on every
backend. All array math is written against an `xp` module (numpy or jax.numpy) so the CPU real
robot and the MJX env share one control law; only the inverse-dynamics call differs
(`mujoco.mj_inverse` vs `mjx.inverse` on the same nominal MJCF).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import mujoco
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import model as model_lib
from srcp_jax.configs import Config

KINDS = ("id", "position_pd", "velocity_pd")


@dataclasses.dataclass(frozen=True)
class ControllerConfig(Config):
    """Vendor controller settings. Gains are link-side PD gains per joint (Nm/rad, Nm s/rad).

    Defaults were calibrated on *training* trajectories so the baseline's tracking errors match
    the paper's Table I baseline column (see docs/design.md, "Calibration of the baseline")."""

    kind: str = "id"
    kp: tuple = (70.0, 280.0, 150.0, 220.0, 60.0, 110.0, 80.0)
    kd: tuple = (2.1, 2.8, 1.5, 2.2, 0.3, 0.55, 0.8)
    kpv: tuple = (2.0,) * 7  # velocity-PD outer gain (JTAS velocity mode default kp 2.0)
    kv: tuple = (25.0, 25.0, 12.0, 12.0, 2.0, 2.0, 0.8)
    ff_period: int = 1  # inner steps between feed-forward recomputations (1 = every 1 ms)
    inner_dt: float = 0.001
    ref_dt: float = 0.05
    # The vendor's estimate of the S1 assist spring (true default: k=20, ref=-1.85).
    s1_spring_est_k: float = 18.0
    s1_spring_est_ref: float = -1.80
    effort_limit: tuple = tuple(float(x) for x in bf.EFFORT_LIMIT)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown controller kind {self.kind!r}; choose from {KINDS}")
        for n in ("kp", "kd", "kpv", "kv", "effort_limit"):
            v = np.asarray(getattr(self, n), dtype=float)
            if v.shape != (7,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"ControllerConfig.{n} must be 7 finite non-negative values, got {v}")
        r = self.ref_dt / self.inner_dt
        if abs(r - round(r)) > 1e-9 or round(r) < 1:
            raise ValueError(f"ref_dt {self.ref_dt} must be a whole multiple of inner_dt {self.inner_dt}")
        if self.ff_period < 1 or round(r) % self.ff_period:
            raise ValueError(f"ff_period {self.ff_period} must divide the {round(r)} inner steps per reference step")

    @property
    def substeps(self) -> int:
        return int(round(self.ref_dt / self.inner_dt))

    def replace(self, **kw) -> "ControllerConfig":
        return dataclasses.replace(self, **kw)

    def config_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]


def hermite(q0, v0, q1, v1, T: float, tau, xp=np):
    """Cubic Hermite interpolation between (q0, v0) at 0 and (q1, v1) at T, evaluated at times
    tau (shape (K,)); returns (q, qd, qdd) of shape (K, 7)."""
    s = (tau / T)[:, None]
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
    q = h00 * q0 + h10 * T * v0 + h01 * q1 + h11 * T * v1
    qd = (d00 * q0 + d10 * T * v0 + d01 * q1 + d11 * T * v1) / T
    qdd = (a00 * q0 + a10 * T * v0 + a01 * q1 + a11 * T * v1) / (T * T)
    return q, qd, qdd


def segment_reference(cfg: ControllerConfig, prev_seg, seg, latency_steps: int = 0, xp=np):
    """Interpolated references for the `substeps` inner steps of one 20 Hz segment.

    seg = (q0, v0, q1, v1): the previous and the new commanded point. A command latency of
    `latency_steps` inner steps means the controller still follows `prev_seg` for the first
    `latency_steps` steps. Returns (q_i, qd_i, qdd_i), each (substeps, 7)."""
    n = cfg.substeps
    tau = xp.arange(n) * cfg.inner_dt
    cur = hermite(*seg, cfg.ref_dt, tau - latency_steps * cfg.inner_dt, xp=xp)
    if isinstance(latency_steps, (int, np.integer)) and latency_steps == 0:
        return cur
    old = hermite(*prev_seg, cfg.ref_dt, tau + (n - latency_steps) * cfg.inner_dt, xp=xp)
    use_old = (xp.arange(n) < latency_steps)[:, None]
    return tuple(xp.where(use_old, o, c) for o, c in zip(old, cur))


def s1_spring_estimate(cfg: ControllerConfig, q, xp=np):
    """Vendor's estimate of the assist-spring torque on each joint (only S1 non-zero)."""
    s1 = xp.asarray([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    return s1 * (-cfg.s1_spring_est_k * (q[..., 1:2] - cfg.s1_spring_est_ref))


def feedback_torque(cfg: ControllerConfig, ff, q_i, qd_i, q, qd, xp=np):
    """One inner step of the control law, given the feed-forward `ff` (ID torque for 'id', gravity
    compensation for the PD kinds, spring estimate already subtracted)."""
    kp, kd = xp.asarray(cfg.kp), xp.asarray(cfg.kd)
    lim = xp.asarray(cfg.effort_limit)
    if cfg.kind == "id":
        tau = ff + kp * (q_i - q) + kd * (qd_i - qd)
    elif cfg.kind == "position_pd":
        tau = ff + kp * (q_i - q) - kd * qd
    else:
        tau = ff + xp.asarray(cfg.kv) * (qd_i + xp.asarray(cfg.kpv) * (q_i - q) - qd)
    return xp.clip(tau, -lim, lim)


class NominalDynamicsCPU:
    """Inverse dynamics of the nominal rigid model with MuJoCo C (the vendor's model)."""

    def __init__(self, params: model_lib.ArmParams = model_lib.ArmParams()):
        self.model = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(params), "nominal model")
        self.data = mujoco.MjData(self.model)

    def inverse(self, q, qd, qdd) -> np.ndarray:
        """(K,7) arrays -> (K,7) joint torques M(q) qdd + c(q, qd) + g(q)."""
        q, qd, qdd = np.atleast_2d(q), np.atleast_2d(qd), np.atleast_2d(qdd)
        out = np.empty_like(q)
        m, d = self.model, self.data
        for k in range(q.shape[0]):
            d.qpos[:] = q[k]
            d.qvel[:] = qd[k]
            d.qacc[:] = qdd[k]
            mujoco.mj_inverse(m, d)
            out[k] = d.qfrc_inverse
        return out

    def gravity(self, q) -> np.ndarray:
        q = np.atleast_2d(q)
        z = np.zeros_like(q)
        return self.inverse(q, z, z)


def feedforward_cpu(cfg: ControllerConfig, nominal: NominalDynamicsCPU, q_i, qd_i, qdd_i) -> np.ndarray:
    """Feed-forward torques for a block of inner steps (recomputed every ff_period steps)."""
    if cfg.kind != "id":
        raise ValueError("feedforward_cpu is for the ID controller; PD kinds use gravity at the measured q")
    idx = np.arange(0, q_i.shape[0], cfg.ff_period)
    ff = nominal.inverse(q_i[idx], qd_i[idx], qdd_i[idx]) - s1_spring_estimate(cfg, q_i[idx])
    return np.repeat(ff, cfg.ff_period, axis=0)[: q_i.shape[0]]
