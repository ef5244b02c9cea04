"""Iterative learning control (ILC): the classical, *privileged* alternative to the learned
reference-correction policy.

ILC learns one feed-forward reference correction δ(t) per trajectory by executing that same
trajectory again and again on the robot. It uses exactly the policy's interface: it sends
corrected 20 Hz reference points (q_f, q̇_f) = (q_r + δ_q, q̇_r + δ_v) through `robot.step` and
reads the encoders (`Reading.q`, `Reading.qd`); it never reads the robot's hidden parameters.
It is privileged because it practises on the very trajectory it is scored on (the RL policy
never sees the test trajectories), so every result is labelled `ILC_LABEL`.

Update law (P-type with lead and Q-filter), iteration k -> k+1, points t = 1 .. T-1
------------------------------------------------------------------------------------
    e_k(t)      = q_r(t) - q_o,k(t)                       (encoder reading after point t)
    δ_q,k+1(t)  = clip( Q[ δ_q,k(t) + L_q · e_k(t + lead) ], ±b_q )
    δ_q(0)      = 0                                       (point 0 is the reset pose, never sent)

* lead (steps of 50 ms): the vendor loop, the SEA compliance and the 2-6 ms command latency make
  the arm answer a change of the commanded point t mostly at t+1..t+2, so δ(t) is learned from
  the error `lead` points later. Errors past the end (t + lead > T-1) repeat the last point's
  error (the arm is at rest there, so that is the static error the last points must remove).
* L (per joint): the learning gain. On a plant that answers with gain g and a pure delay equal
  to `lead`, the error contracts by |1 - g L| per iteration (`tests/test_ilc.py` checks this).
* Q: a zero-phase low-pass, a first-order IIR y <- y + α (x - y) run forward then backward over
  the whole trajectory (`q_filter`), α from `mdp.filter_alpha` (a single pass has gain 1/√2 at
  `q_cutoff_hz`, the forward-backward pair 1/2, i.e. -6 dB, and no phase shift). DC passes
  exactly (each pass starts from its first input sample); Nyquist (10 Hz at 20 Hz) is attenuated
  by (α / (2 - α))². It keeps the learning robust against the high-frequency part of the error
  that the plant cannot follow or that is encoder noise. `q_cutoff_hz=None` switches it off.
* Bound: |δ_q| <= bound_scale · a_max,q and |δ_v| <= bound_scale · a_max,v, where a_max is the
  policy's action bound (`mdp.a_max(MDPConfig())`: 0.95 q̇_lim dt/2, 0.95 q̈_lim dt/2). The
  default bound_scale = 1 gives ILC exactly the correction authority of the RL policy, so a
  comparison isolates how the correction is found. The commanded point is then clipped to the
  joint limits and ±q̇_lim (`baxter_facts`), as the robot itself would.
* Velocity correction (`velocity_mode`):
    'derived' (default): δ_v = dδ_q/dt by central differences (one-sided at the ends), clipped
       to ±b_v. The corrected reference (q_r + δ_q, q̇_r + δ_v) is then a consistent trajectory
       for the controller's Hermite interpolation (a shifted position with an unchanged velocity
       makes the interpolated segment bend back and forth).
    'independent': a second P-type law on e_v = q̇_r - q̇_o with gain L_v, same lead, Q and bound.
    'none': δ_v = 0.
* Aborted iterations (the robot's path-tolerance / joint-limit safety stop): the aborted
  execution's correction is discarded; the next correction is recomputed from the last
  *non-aborted* iteration's correction and error with the gain halved (a back-tracking step;
  each further abort halves it again; a completed iteration keeps the reduced gain). If the very
  first (uncorrected) execution aborts, its error over the points reached is used, again with the
  gain halved. Non-finite readings contribute zero error.
* Iterations: execution 0 is the uncorrected reference (the baseline); executions 1..K use the
  learned corrections. The score of a trajectory is execution K, whatever it is (aborted or not);
  the best execution is never picked.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Union

import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation as ev
from srcp_jax.configs import Config

ILC_LABEL = "ILC (privileged: practises on the test trajectory)"
VELOCITY_MODES = ("derived", "independent", "none")
DT = 0.05  # the 20 Hz reference rate


def _seven(x, name: str) -> tuple:
    v = np.broadcast_to(np.asarray(x, dtype=float), (7,))
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"ILCConfig.{name} must be finite and non-negative (a scalar or 7 values), got {x}")
    return tuple(float(a) for a in v)


@dataclasses.dataclass(frozen=True)
class ILCConfig(Config):
    """ILC settings (see the module docstring). Gains may be given as a scalar or 7 values.

    Defaults: the best final-iteration (K = 10) mean Σ error of the grid lead {0, 1, 2} x L_q {0.5, 1}
    (all joints) x Q cut-off {2, 4} Hz x velocity_mode {derived, independent} on the first 8 TRAINING
    trajectories at 0 kg, hidden seed 0 (`python experiments/ilc_baseline.py --sweep --sweep-n 8`,
    results/baseline_ilc/gain_sweep.json): lead 2, L_q 0.5, 4 Hz, derived -> 0.72 (1e-2 rad) from
    6.99 uncorrected. lead 1 was within 2 % (0.73); L_q = 1 with a 4 Hz filter diverges after
    ~5 iterations (1.4-1.8 at K = 10); 'independent' velocity learning was 5-8 % worse than
    'derived' everywhere. gain_v is the value used in the sweep's 'independent' rows."""

    iterations: int = 10
    gain_q: tuple = (0.5,) * 7  # L_q per joint
    gain_v: tuple = (0.5,) * 7  # L_v per joint (velocity_mode='independent' only)
    lead: int = 2  # steps of 50 ms
    q_cutoff_hz: Optional[float] = 4.0  # zero-phase Q-filter cut-off; None = no filter
    bound_scale: float = 1.0  # correction bound = bound_scale * mdp.a_max(MDPConfig())
    velocity_mode: str = "derived"
    abort_gain_factor: float = 0.5  # gain multiplier after an aborted iteration
    dt: float = DT

    def __post_init__(self):
        object.__setattr__(self, "gain_q", _seven(self.gain_q, "gain_q"))
        object.__setattr__(self, "gain_v", _seven(self.gain_v, "gain_v"))
        if isinstance(self.iterations, bool) or int(self.iterations) != self.iterations or self.iterations < 0:
            raise ValueError(f"ILCConfig.iterations must be a non-negative integer, got {self.iterations}")
        if isinstance(self.lead, bool) or int(self.lead) != self.lead or self.lead < 0:
            raise ValueError(f"ILCConfig.lead must be a non-negative integer (steps), got {self.lead}")
        if self.q_cutoff_hz is not None and not (0.0 < self.q_cutoff_hz < 0.5 / self.dt):
            raise ValueError(f"ILCConfig.q_cutoff_hz must be in (0, {0.5 / self.dt:g}) Hz (Nyquist) or None, "
                             f"got {self.q_cutoff_hz}")
        if not (np.isfinite(self.bound_scale) and self.bound_scale > 0):
            raise ValueError(f"ILCConfig.bound_scale must be positive, got {self.bound_scale}")
        if self.velocity_mode not in VELOCITY_MODES:
            raise ValueError(f"ILCConfig.velocity_mode must be one of {VELOCITY_MODES}, got {self.velocity_mode!r}")
        if not (0.0 < self.abort_gain_factor <= 1.0):
            raise ValueError(f"ILCConfig.abort_gain_factor must be in (0, 1], got {self.abort_gain_factor}")
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "lead", int(self.lead))

    def replace(self, **kw) -> "ILCConfig":
        return dataclasses.replace(self, **kw)


def correction_bounds(cfg: ILCConfig) -> tuple[np.ndarray, np.ndarray]:
    """(b_q, b_v), each (7,): bound_scale times the policy's action bound a_max."""
    from srcp_jax import mdp as mdp_lib

    a = np.asarray(mdp_lib.a_max(mdp_lib.MDPConfig(dt=cfg.dt)), dtype=float)
    return cfg.bound_scale * a[:7], cfg.bound_scale * a[7:]


def q_filter_alpha(cutoff_hz: float, dt: float = DT) -> float:
    """α of one first-order pass (gain 1/√2 at cutoff_hz), the MDP's own closed form."""
    from srcp_jax import mdp as mdp_lib

    return float(mdp_lib.filter_alpha(mdp_lib.MDPConfig(dt=dt, filter_cutoff_hz=cutoff_hz)))


def q_filter(x: np.ndarray, cutoff_hz: Optional[float], dt: float = DT) -> np.ndarray:
    """Zero-phase low-pass along axis 0: first-order IIR forward, then backward. Each pass starts
    at its first input sample, so a constant passes unchanged. None: identity."""
    x = np.asarray(x, dtype=float)
    if cutoff_hz is None or x.shape[0] == 0:
        return x.copy()
    a = q_filter_alpha(cutoff_hz, dt)

    def one_pass(u):
        y = np.empty_like(u)
        y[0] = u[0]
        for t in range(1, u.shape[0]):
            y[t] = y[t - 1] + a * (u[t] - y[t - 1])
        return y

    return one_pass(one_pass(x)[::-1])[::-1]


def _shift(e: np.ndarray, lead: int) -> np.ndarray:
    """e(t + lead) for t = 0..T-1, the last row repeated past the end."""
    if lead == 0:
        return e.copy()
    idx = np.minimum(np.arange(e.shape[0]) + lead, e.shape[0] - 1)
    return e[idx]


def tracking_errors(log: ev.EpisodeLog) -> tuple[np.ndarray, np.ndarray]:
    """(e_q, e_v), (T, 7): reference minus reading; 0 at t = 0, past an abort and where a reading
    is not finite (no information there)."""
    eq = log.q_ref - log.q_obs
    ev_ = log.qd_ref - log.qd_obs
    for e in (eq, ev_):
        e[0] = 0.0
        e[log.n_reached:] = 0.0
        e[~np.isfinite(e)] = 0.0
    return eq, ev_


def ilc_update(cfg: ILCConfig, delta_q: np.ndarray, delta_v: np.ndarray, log: ev.EpisodeLog,
               gain_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One ILC update from an execution's log: returns the next (δ_q, δ_v), each (T, 7)."""
    b_q, b_v = correction_bounds(cfg)
    eq, ev_ = tracking_errors(log)
    Lq = gain_scale * np.asarray(cfg.gain_q)
    new_q = np.zeros_like(delta_q)
    new_q[1:] = q_filter(delta_q[1:] + Lq * _shift(eq, cfg.lead)[1:], cfg.q_cutoff_hz, cfg.dt)
    new_q = np.clip(new_q, -b_q, b_q)
    new_q[0] = 0.0
    if cfg.velocity_mode == "derived":
        new_v = np.gradient(new_q, cfg.dt, axis=0) if new_q.shape[0] > 1 else np.zeros_like(new_q)
    elif cfg.velocity_mode == "independent":
        Lv = gain_scale * np.asarray(cfg.gain_v)
        new_v = np.zeros_like(delta_v)
        new_v[1:] = q_filter(delta_v[1:] + Lv * _shift(ev_, cfg.lead)[1:], cfg.q_cutoff_hz, cfg.dt)
    else:
        new_v = np.zeros_like(delta_v)
    new_v = np.clip(new_v, -b_v, b_v)
    new_v[0] = 0.0
    return new_q, new_v


def additive_corrector(delta_q: np.ndarray, delta_v: np.ndarray) -> Callable:
    """A `run_reference` corrector that commands (q_r + δ_q, q̇_r + δ_v) at point t+1, clipped
    to the joint position limits and ±q̇_lim."""

    def corr(t, reading, q_ref, qd_ref):
        del reading
        qf = np.clip(q_ref[t + 1] + delta_q[t + 1], bf.Q_LOWER, bf.Q_UPPER)
        qdf = np.clip(qd_ref[t + 1] + delta_v[t + 1], -bf.QD_LIMIT, bf.QD_LIMIT)
        return qf, qdf

    return corr


def sum_error(log: ev.EpisodeLog) -> float:
    """Σ over joints of the time-averaged |q_o - q_r| (rad; the Table I quantity of one run)."""
    return float(np.sum(ev.episode_errors(log)["joint_err"]))


def run_ilc(robot_or_factory: Union[object, Callable[[], object]], q_ref: np.ndarray, qd_ref: np.ndarray,
            cfg: ILCConfig = ILCConfig(), callback: Optional[Callable[[int, ev.EpisodeLog], None]] = None):
    """Learn a correction for one trajectory over cfg.iterations repetitions.

    robot_or_factory: a robot (`reset`/`step`) or a zero-argument callable that makes one.
    Returns (final EpisodeLog, sums) with sums[k] the Σ joint error (rad) of execution k,
    k = 0 (uncorrected) .. cfg.iterations (the scored execution, the returned log). The log's
    extras['ilc'] holds the per-execution Σ errors, abort flags, gain scales, and the final
    correction."""
    robot = robot_or_factory if hasattr(robot_or_factory, "step") else robot_or_factory()
    q_ref = np.asarray(q_ref, dtype=float)
    qd_ref = np.asarray(qd_ref, dtype=float)
    if q_ref.ndim != 2 or q_ref.shape[1] != 7 or q_ref.shape != qd_ref.shape or q_ref.shape[0] < 2:
        raise ValueError(f"q_ref and qd_ref must both be (T >= 2, 7), got {q_ref.shape} and {qd_ref.shape}")
    T = q_ref.shape[0]
    dq, dv = np.zeros((T, 7)), np.zeros((T, 7))
    last_ok = None  # (δ_q, δ_v, log) of the last non-aborted execution
    gain_scale = 1.0
    sums, aborted, scales = [], [], []
    log = None
    for k in range(cfg.iterations + 1):
        log = ev.run_reference(robot, q_ref, qd_ref, additive_corrector(dq, dv))
        sums.append(sum_error(log))
        aborted.append(bool(log.aborted))
        scales.append(gain_scale)
        if callback:
            callback(k, log)
        if k == cfg.iterations:
            break
        if log.aborted:
            gain_scale *= cfg.abort_gain_factor
            base = last_ok if last_ok is not None else (dq, dv, log)
        else:
            last_ok = (dq, dv, log)
            base = last_ok
        dq, dv = ilc_update(cfg, base[0], base[1], base[2], gain_scale)
    log.extras["ilc"] = {"sum_error_rad": sums, "aborted": aborted, "gain_scale": scales,
                         "delta_q": dq, "delta_v": dv}
    return log, sums
