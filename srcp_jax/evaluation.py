"""Tracking metrics (defined once) and trajectory-set evaluation on the real robot.

Metric definitions (the paper's Tables I and II):
* Errors are sampled at the 20 Hz reference points t = 1 .. T-1 of a trajectory (t = 0 is the
  reset pose and carries no tracking information; the paper averages "by the number of points").
* Per-trajectory joint error: the time-average of |q_o^j(t) - q_r^j(t)| per joint j, with q_o the
  encoder reading after the command for point t and q_r the *uncorrected* reference.
* Table I: mean ± SD across trajectories per joint; for Σ, mean ± SD across trajectories of the
  per-trajectory sum over joints (not the sum of SDs). Units 1e-2 rad.
* Table II: per trajectory the time-average of the Euclidean distance between the end-effector
  point at q_o and at q_r (forward kinematics of the nominal model); mean ± SD across trajectories,
  in cm. The EE point is the electric-gripper tool point if a gripper is mounted, else `left_hand`.
* An aborted trajectory is scored over the points it reached and counted in `aborts`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import mujoco
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import model as model_lib


@dataclasses.dataclass
class EpisodeLog:
    q_ref: np.ndarray  # (T, 7) uncorrected reference
    qd_ref: np.ndarray
    q_obs: np.ndarray  # (T, 7) encoder readings (row 0: after reset)
    qd_obs: np.ndarray
    q_cmd: np.ndarray  # (T, 7) commanded (corrected) reference (row 0 = reference start)
    qd_cmd: np.ndarray
    n_reached: int  # points reached (T unless aborted)
    aborted: bool
    abort_reason: str
    extras: dict = dataclasses.field(default_factory=dict)


class EEKinematics:
    """Forward kinematics of the EE point on the nominal model (MuJoCo C)."""

    def __init__(self, gripper: bool = False):
        self.m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams(gripper=gripper)))
        self.d = mujoco.MjData(self.m)
        name = "gripper_tip" if gripper else "left_hand"
        self.site = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, name)
        self.name = name

    def __call__(self, q: np.ndarray) -> np.ndarray:
        q = np.atleast_2d(q)
        out = np.empty((q.shape[0], 3))
        for t in range(q.shape[0]):
            self.d.qpos[:] = q[t]
            mujoco.mj_kinematics(self.m, self.d)
            out[t] = self.d.site_xpos[self.site]
        return out


def run_reference(robot, q_ref: np.ndarray, qd_ref: np.ndarray,
                  corrector: Optional[Callable] = None) -> EpisodeLog:
    """Execute one trajectory on a robot (`reset`/`step` interface).

    corrector(t, reading, q_ref, qd_ref) -> (q_f, qd_f) returns the point to command for t+1;
    None sends the uncorrected reference (the baseline)."""
    q_ref = np.asarray(q_ref, dtype=float)
    qd_ref = np.asarray(qd_ref, dtype=float)
    T = q_ref.shape[0]
    q_obs = np.full((T, 7), np.nan)
    qd_obs = np.full((T, 7), np.nan)
    q_cmd, qd_cmd = q_ref.copy(), qd_ref.copy()
    rd = robot.reset(q_ref[0])
    q_obs[0], qd_obs[0] = rd.q, rd.qd
    aborted, reason, n = False, "", 1
    for t in range(T - 1):
        if corrector is None:
            qf, qdf = q_ref[t + 1], qd_ref[t + 1]
        else:
            qf, qdf = corrector(t, rd, q_ref, qd_ref)
        q_cmd[t + 1], qd_cmd[t + 1] = qf, qdf
        rd = robot.step(qf, qdf)
        q_obs[t + 1], qd_obs[t + 1] = rd.q, rd.qd
        n = t + 2
        if rd.aborted:
            aborted, reason = True, rd.abort_reason
            break
    return EpisodeLog(q_ref, qd_ref, q_obs, qd_obs, q_cmd, qd_cmd, n, aborted, reason)


def episode_errors(log: EpisodeLog, ee: Optional[EEKinematics] = None) -> dict:
    """Per-trajectory metrics of one episode (see module docstring)."""
    sl = slice(1, log.n_reached)
    if log.n_reached < 2:
        return {"joint_err": np.full(7, np.nan), "joint_vel_err": np.full(7, np.nan), "ee_err": np.nan,
                "n_points": 0, "aborted": log.aborted}
    dq = np.abs(log.q_obs[sl] - log.q_ref[sl])
    dv = np.abs(log.qd_obs[sl] - log.qd_ref[sl])
    ok = np.all(np.isfinite(dq), axis=1)
    out = {"joint_err": dq[ok].mean(0), "joint_vel_err": dv[ok].mean(0), "n_points": int(ok.sum()),
           "aborted": log.aborted}
    if ee is not None:
        out["ee_err"] = float(np.linalg.norm(ee(log.q_obs[sl][ok]) - ee(log.q_ref[sl][ok]), axis=1).mean())
    return out


def smoothness(log: EpisodeLog, u: Optional[np.ndarray] = None, a_applied: Optional[np.ndarray] = None,
               a_max: Optional[np.ndarray] = None, clipped: Optional[np.ndarray] = None, dt: float = 0.05,
               bound_tol: float = 0.01) -> dict:
    """Smoothness and safety of the commanded (corrected) reference of one episode.

    jerk_rms: RMS over joints and points of the third finite difference of q_cmd at 20 Hz,
    Δ³q_cmd / dt³ (rad/s³); jerk_ref_rms: the same of the uncorrected reference (the baseline
    commands the reference itself, so the two are equal there); max_correction_rad:
    max |q_cmd - q_ref|; fraction_at_bound: fraction of raw action components u within bound_tol
    of 0 or 1 (bang-bang); fraction_applied_at_bound: fraction of filtered corrections at
    >= (1 - bound_tol) a_max; fraction_clipped: mean fraction of the 14 dims a limit clip changed."""
    n = int(log.n_reached)
    out = {}
    qc, qr = log.q_cmd[:n], log.q_ref[:n]
    if n >= 4:
        out["jerk_rms"] = float(np.sqrt(np.mean((np.diff(qc, 3, axis=0) / dt ** 3) ** 2)))
        out["jerk_ref_rms"] = float(np.sqrt(np.mean((np.diff(qr, 3, axis=0) / dt ** 3) ** 2)))
    else:
        out["jerk_rms"] = out["jerk_ref_rms"] = float("nan")
    out["max_correction_rad"] = float(np.max(np.abs(qc[1:] - qr[1:]))) if n > 1 else 0.0
    if u is not None:
        u = np.asarray(u)
        out["fraction_at_bound"] = float(np.mean((u <= bound_tol) | (u >= 1.0 - bound_tol))) if u.size else float("nan")
    if a_applied is not None and a_max is not None:
        a = np.asarray(a_applied)
        out["fraction_applied_at_bound"] = (float(np.mean(np.abs(a) >= (1.0 - bound_tol) * np.asarray(a_max)))
                                            if a.size else float("nan"))
    if clipped is not None:
        c = np.asarray(clipped)
        out["fraction_clipped"] = float(c.mean()) if c.size else float("nan")
    return out


def summarize(per_traj: list[dict]) -> dict:
    """Table I / II statistics across trajectories."""
    je = np.stack([p["joint_err"] for p in per_traj])  # (N, 7)
    je = je[np.all(np.isfinite(je), axis=1)]
    s = je.sum(1)
    out = {
        "per_joint_error_1e-2rad": (je.mean(0) * 100).tolist(),
        "per_joint_error_sd_1e-2rad": (je.std(0, ddof=1) * 100).tolist() if len(je) > 1 else [0.0] * 7,
        "sum_error_1e-2rad": float(s.mean() * 100),
        "sum_error_sd_1e-2rad": float(s.std(ddof=1) * 100) if len(s) > 1 else 0.0,
        "n_trajectories": len(per_traj),
        "aborts": int(sum(p["aborted"] for p in per_traj)),
    }
    if "ee_err" in per_traj[0]:
        ee = np.array([p["ee_err"] for p in per_traj], dtype=float)
        ee = ee[np.isfinite(ee)]
        out["ee_error_cm"] = float(ee.mean() * 100)
        out["ee_error_sd_cm"] = float(ee.std(ddof=1) * 100) if len(ee) > 1 else 0.0
    vel = np.stack([p["joint_vel_err"] for p in per_traj])
    vel = vel[np.all(np.isfinite(vel), axis=1)]
    out["per_joint_vel_error"] = vel.mean(0).tolist()
    return out


PAPER_BASELINE = {
    0.0: {"per_joint": [2.75, 1.13, 1.07, 0.66, 0.51, 0.38, 0.35], "sum": 6.87, "ee_cm": 3.12},
    0.9: {"per_joint": [3.32, 2.31, 1.38, 0.79, 0.62, 0.62, 0.30], "sum": 9.36, "ee_cm": 4.35},
}


def format_table1(columns: dict[str, dict]) -> str:
    """Markdown Table I. columns: name -> summary (from `summarize`)."""
    names = list(columns)
    lines = ["| Joint | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for j in range(7):
        cells = [f"{c['per_joint_error_1e-2rad'][j]:.2f} ± {c['per_joint_error_sd_1e-2rad'][j]:.2f}"
                 for c in columns.values()]
        lines.append(f"| {j + 1} ({bf.JOINT_NAMES[j][5:]}) | " + " | ".join(cells) + " |")
    cells = [f"{c['sum_error_1e-2rad']:.2f} ± {c['sum_error_sd_1e-2rad']:.2f}" for c in columns.values()]
    lines.append("| Σ | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table2(columns: dict[str, dict]) -> str:
    names = list(columns)
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines.append("| " + " | ".join(f"{c['ee_error_cm']:.2f} ± {c['ee_error_sd_cm']:.2f}" for c in columns.values())
                 + " |")
    return "\n".join(lines)


def evaluate_set(robot_factory: Callable[[], object], trajs, n: Optional[int] = None,
                 corrector_factory: Optional[Callable] = None, gripper: bool = False,
                 keep_logs: int = 1, progress: Optional[Callable[[int, int], None]] = None):
    """Run every trajectory of a TrajectorySet on one robot; returns (summary, per_traj, logs)."""
    robot = robot_factory()
    ee = EEKinematics(gripper)
    n = trajs.q.shape[0] if n is None else min(n, trajs.q.shape[0])
    per, logs = [], []
    for i in range(n):
        L = int(trajs.lengths[i])
        corr = corrector_factory() if corrector_factory else None
        log = run_reference(robot, trajs.q[i, :L], trajs.qd[i, :L], corr)
        per.append(episode_errors(log, ee))
        if i < keep_logs:
            logs.append(log)
        if progress:
            progress(i + 1, n)
    return summarize(per), per, logs


def error_statistics(per_traj_logs: list[EpisodeLog]) -> dict:
    """Per-joint mean μ and SD σ of |Δq| and |Δq̇| over all points (the state's error scaling)."""
    dq, dv = [], []
    for log in per_traj_logs:
        sl = slice(1, log.n_reached)
        dq.append(np.abs(log.q_obs[sl] - log.q_ref[sl]))
        dv.append(np.abs(log.qd_obs[sl] - log.qd_ref[sl]))
    dq, dv = np.concatenate(dq), np.concatenate(dv)
    return {"mu_q": dq.mean(0).tolist(), "sd_q": dq.std(0).tolist(), "mu_v": dv.mean(0).tolist(),
            "sd_v": dv.std(0).tolist(), "n_points": int(dq.shape[0])}
