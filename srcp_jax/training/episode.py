"""One episode of a policy on a robot (the online loop's and the driver's protocol).

At each 20 Hz step `policy.make_policy_step` (the one MDP of `srcp_jax.mdp`) builds s(t) from the
encoders, samples u ~ π(·|s) (or takes the mode), filters / bounds / clips it and the corrected
point is sent (`robot.step`); the next reading scores the step (reward against the uncorrected
reference) and (s, u, r, s', terminal, truncated) is recorded.

Flags all the way to the critic target: `terminal` = the robot's safety abort (path tolerance,
joint limit, divergence): no bootstrap; `truncated` = the trajectory's end, or an episode ended by
a fault that is not the policy's doing (encoder readings missing for more than
`max_missing_readings` steps, a robot exception): bootstrapped.

Faults: a non-finite reading holds the last valid observation (counted); too many in a row stop
the robot (`safe_stop`) and end the episode; a non-finite command (impossible after
`mdp.apply_action`, checked anyway) is replaced by the uncorrected reference point; every command
is within the joint / velocity limits and |q_f - q_r| <= a_max (the MDP's filter and clip).
`run_episode` never raises on robot faults: the episode is recorded as aborted with its reason.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Optional

import jax.numpy as jnp
import numpy as np

from srcp_jax import evaluation
from srcp_jax import mdp
from srcp_jax import policy as policy_lib


@dataclasses.dataclass
class EpisodeResult:
    transitions: dict  # name -> (n, ...) float32 arrays (Transition fields); n may be 0
    log: evaluation.EpisodeLog
    u: np.ndarray  # (n, 14) raw actions
    a_applied: np.ndarray  # (n, 14) filtered, rescaled corrections
    clipped: np.ndarray  # (n,) fraction of the 14 dims changed by a clip
    reward: np.ndarray  # (n,)
    missing_readings: int
    fallback_commands: int
    latencies_s: np.ndarray  # (n,) policy call latency
    missed_deadlines: int
    robot_time_s: float
    abort_kind: str  # "", "safety", "fault"


def _finite(*xs) -> bool:
    return all(bool(np.all(np.isfinite(x))) for x in xs)


def run_episode(robot, step_fn, mdp_cfg: mdp.MDPConfig, actor_params, q_ref: np.ndarray, qd_ref: np.ndarray, key, *,
                max_missing_readings: int = 3, realtime: bool = False, period_s: float = 0.05,
                on_transition: Optional[Callable[[int, dict], Any]] = None) -> EpisodeResult:
    """Execute one reference trajectory with the policy (see module docstring).

    step_fn: `policy.make_policy_step(sac_cfg, mdp_cfg, deterministic)`. on_transition(t, transition_dict) is called as each
    transition completes and may return new actor params for the next step (acting_update='step')
    or None."""
    q_ref = np.asarray(q_ref, np.float64)
    qd_ref = np.asarray(qd_ref, np.float64)
    L = q_ref.shape[0]
    if q_ref.ndim != 2 or q_ref.shape[1] != 7 or qd_ref.shape != q_ref.shape or L < 2:
        raise ValueError(f"run_episode expects q_ref, qd_ref of shape (T >= 2, 7), got {q_ref.shape}, {qd_ref.shape}")
    ref = policy_lib.padded_reference(q_ref, qd_ref)
    q_obs = np.full((L, 7), np.nan)
    qd_obs = np.full((L, 7), np.nan)
    q_cmd, qd_cmd = q_ref.copy(), qd_ref.copy()
    obs_l, u_l, a_l, r_l, term_l, trunc_l, clip_l, lat_l = [], [], [], [], [], [], [], []
    missing = consecutive = fallback = missed = 0
    abort_kind, reason, aborted = "", "", False

    rd = robot.reset(q_ref[0])
    if not _finite(rd.q, rd.qd):
        raise RuntimeError("robot.reset returned a non-finite reading")
    last_valid = (np.asarray(rd.q, np.float64), np.asarray(rd.qd, np.float64))
    q_obs[0], qd_obs[0] = last_valid
    carry = mdp.carry_init(mdp_cfg, ref[0][0], ref[1][0])
    hist = mdp.history_init(jnp.zeros(14, jnp.float32))
    a_prev = jnp.zeros(14, jnp.float32)
    n_reached = 1
    t_wall0 = time.perf_counter()
    for t in range(L):
        # ---- observe point t, score step t-1, act for t+1 (one jitted call) -------------------------
        t_call = time.perf_counter()
        hist, carry, a_applied, packed = step_fn(actor_params, hist, carry, a_prev, np.concatenate(last_valid),
                                                 np.bool_(t == 0), *ref, np.int32(t), key)
        out = policy_lib.unpack(np.asarray(packed))
        obs, r = out["obs"], out["reward"]
        lat_l.append(time.perf_counter() - t_call)
        if t > 0:  # complete transition t-1
            tr = {"obs": obs_l[-1], "action_u": u_l[-1], "reward": np.float32(r), "next_obs": obs,
                  "terminal": np.float32(abort_kind == "safety"),
                  "truncated": np.float32(abort_kind != "safety" and (aborted or t == L - 1))}
            r_l.append(float(r))
            term_l.append(tr["terminal"])
            trunc_l.append(tr["truncated"])
            if on_transition is not None:
                new_params = on_transition(t - 1, tr)
                if new_params is not None:
                    actor_params = new_params
        if aborted or t == L - 1:
            break
        u_np, q_f, qd_f = out["u"][:mdp.action_dim(mdp_cfg)], out["q_f"].astype(np.float64), out["qd_f"].astype(np.float64)
        if not _finite(q_f, qd_f):  # cannot happen after apply_action; never send it anyway
            fallback += 1
            q_f, qd_f = q_ref[t + 1].copy(), qd_ref[t + 1].copy()
        obs_l.append(obs)
        u_l.append(u_np)
        a_l.append(out["a_applied"])
        clip_l.append(out["clipped"])
        a_prev = a_applied
        if realtime:  # the command for point t+1 is due one period after reading t
            deadline = t_wall0 + (t + 1) * period_s
            now = time.perf_counter()
            if now > deadline:
                missed += 1
            else:
                time.sleep(deadline - now)
        q_cmd[t + 1], qd_cmd[t + 1] = q_f, qd_f
        try:
            rd = robot.step(q_f, qd_f)
        except Exception as e:  # a driver error: stop safely, keep the data, never crash the loop
            try:
                robot.safe_stop()
            except Exception:
                pass
            aborted, abort_kind, reason = True, "fault", f"robot error: {type(e).__name__}: {e}"
            break
        n_reached = t + 2
        if _finite(rd.q, rd.qd):
            last_valid = (np.asarray(rd.q, np.float64), np.asarray(rd.qd, np.float64))
            consecutive = 0
        else:
            missing += 1
            consecutive += 1
        q_obs[t + 1], qd_obs[t + 1] = last_valid
        if rd.aborted:
            aborted, abort_kind, reason = True, "safety", rd.abort_reason
        elif consecutive > max_missing_readings:
            robot.safe_stop()
            aborted, abort_kind, reason = True, "fault", f"encoder: {consecutive} consecutive missing readings"
    n = len(r_l)
    if abort_kind == "fault" and n:
        trunc_l[-1] = np.float32(1.0)  # ended by a fault, not by the policy: bootstrap
    obs_a = np.asarray(obs_l[:n], np.float32).reshape(n, -1)
    next_obs = np.concatenate([obs_a[1:], obs[None]], 0) if n else obs_a
    transitions = {"obs": obs_a, "action_u": np.asarray(u_l[:n], np.float32).reshape(n, -1),
                   "reward": np.asarray(r_l, np.float32), "next_obs": np.asarray(next_obs, np.float32),
                   "terminal": np.asarray(term_l, np.float32), "truncated": np.asarray(trunc_l, np.float32)}
    log = evaluation.EpisodeLog(q_ref, qd_ref, q_obs, qd_obs, q_cmd, qd_cmd, n_reached, aborted, reason)
    return EpisodeResult(transitions=transitions, log=log, u=transitions["action_u"],
                         a_applied=np.asarray(a_l[:n], np.float32).reshape(n, -1),
                         clipped=np.asarray(clip_l[:n], np.float32), reward=transitions["reward"],
                         missing_readings=missing, fallback_commands=fallback,
                         latencies_s=np.asarray(lat_l, np.float64), missed_deadlines=missed,
                         robot_time_s=(n_reached - 1) * period_s, abort_kind=abort_kind)


# ------------------------------------------------------------------------------------------------
# Episode metrics
# ------------------------------------------------------------------------------------------------


def episode_metrics(res: EpisodeResult, mdp_cfg: mdp.MDPConfig, ee: Optional[evaluation.EEKinematics] = None) -> dict:
    """Tracking (Table I definitions, sampled actions), reward, smoothness and safety of one episode."""
    err = evaluation.episode_errors(res.log, ee)
    out = {"sum_error_1e-2rad": float(np.sum(err["joint_err"]) * 100),
           "vel_error_sum": float(np.sum(err["joint_vel_err"])),
           "reward_mean": float(res.reward.mean()) if res.reward.size else float("nan"),
           "steps": int(res.reward.size), "aborted": bool(res.log.aborted), "abort_kind": res.abort_kind,
           "abort_reason": res.log.abort_reason, "missing_readings": res.missing_readings,
           "fallback_commands": res.fallback_commands, "missed_deadlines": res.missed_deadlines,
           "robot_time_s": res.robot_time_s}
    if ee is not None:
        out["ee_error_cm"] = float(err["ee_err"] * 100)
    out.update(evaluation.smoothness(res.log, u=res.u, a_applied=res.a_applied, a_max=np.asarray(mdp.a_max(mdp_cfg)),
                                     clipped=res.clipped))
    lat = res.latencies_s[1:] * 1e3
    out["latency_ms_mean"] = float(lat.mean()) if lat.size else float("nan")
    out["latency_ms_max"] = float(lat.max()) if lat.size else float("nan")
    return out
