"""The SRCP MDP, written once: action bounds and scaling, the 4 Hz filter, the corrected
reference and its limit clipping, the 112-element state, and the reward.

One file on purpose: the MDP is written once (config, action path, state, reward,
post-physics), so every backend calls the same functions.

The MJX env, the learned-dynamics env and the CPU "real robot" loop all call these functions
unchanged. Every function works on ONE environment with `jnp`, has no Python control flow on
traced values (branches only on the static, hashable `MDPConfig`), and is vmappable. Jit them
with the config closed over or static: `jax.jit(functools.partial(reward, cfg))` or
`jax.jit(reward, static_argnums=0)`.

Spec (Pavlichenko & Behnke, ICRA 2022, "Action Space", "State Space", "Reward Function")
-----------------------------------------------------------------------------------------
Control step dt = 0.05 s (20 Hz). At step t the policy (Beta) outputs u(t) in [0, 1]^14.

Action.  a(t) = [a_q(t), a_v(t)] in [-a_max, a_max], a_max,q = 0.95 q̇_lim dt / 2 and
a_max,v = 0.95 q̈_lim dt / 2 (`a_max`). `scale_action` maps u -> (2u - 1) a_max after replacing
NaN by 0.5 (zero correction) and clipping u to [0, 1] (`sanitize` reports the NaN).

Filter.  The scaled action goes through a first-order IIR low-pass y <- y + α (x - y), y(0) = 0.
Its output is a convex combination of in-bound inputs, so it never leaves [-a_max, a_max]
(it is clipped again anyway, against rounding). α is chosen so that the discrete filter's gain
at f_c = 4 Hz is exactly 1/√2: with H(z) = α / (1 - (1-α) z^-1), ω_c = 2π f_c dt, c = cos ω_c,
|H(e^{jω_c})|² = 1/2 <=> β² - 2(2 - c) β + 1 = 0 for β = 1 - α, whose root in (0, 1) gives

    α = c - 1 + sqrt(c² - 4c + 3)        (`filter_alpha`; 0.672624 for 4 Hz at 20 Hz).

The root is real and α in (0, 1) for every 0 < f_c < Nyquist (validated by `MDPConfig`).

Corrected reference.  q_f(t+1) = q_r(t+1) + a_q, q̇_f(t+1) = q̇_r(t+1) + a_v with the FILTERED
action, then (`correct_reference`): q_f clipped to the joint limits, q̇_f to ±q̇_lim; then the
finite differences from the previous *corrected* point are clipped, |q_f - q_f,prev| <= q̇_lim dt
and |q̇_f - q̇_f,prev| <= q̈_lim dt; then the joint and velocity limits once more. If the previous
point is within the limits (it is, by induction from `carry_init`), the final point satisfies
all four constraints at once. `apply_action` chains scale -> filter -> correct so every backend
calls the same single function.

State (Eq. 1), 112 = 8 x 14:
    s(t) = [p_o(t-2), a(t-2), p_o(t-1), a(t-1), p_o(t), Δp_o(t), p_r(t+1), p_r(t+2)],
p = [q (7), q̇ (7)], a = [a_q (7), a_v (7)], Δp_o(t) = p_o(t) - p_r(t). Slices in `OBS_SLICES`.
Scaling: q -> 2 (q - lo)/(hi - lo) - 1, q̇ -> q̇/q̇_lim, a -> a/a_max, Δq -> Δq/err_q_scale,
Δq̇ -> Δq̇/err_v_scale, where err_*_scale = μ_j + 3σ_j of the baseline's per-joint errors
(`MDPConfig.with_error_stats`). Every scaled term is then clipped to ±obs_clip (default 1, the
paper's [-1, 1]; observed velocities or errors beyond the interval saturate).
Decisions:
  * a(t-1), a(t-2) in the state are the FILTERED, rescaled corrections actually applied (the
    filter output y, i.e. `apply_action`'s `a_applied`), so the filter's internal state is
    observable and the state is Markov w.r.t. the filter. The further limit clipping of the
    corrected reference is not folded in (it is reported in `info`).
  * The critic sees the raw policy sample u in [0, 1]^14 mapped to [-1, 1]:
    `critic_action(u) = 2u - 1` (the quantity the actor's log-prob refers to; callers store
    the sanitised u).
  * At t < 2 the missing past observations repeat p_o(0) and the missing past actions are 0
    (`history_init`).
  * References past the trajectory end: the last point held with zero velocity
    (`reference_window`, index clamped to length - 1, q̇ zeroed for indices >= length).
  * Ablations `include_history=False` / `include_delta=False` zero those slots; the state
    stays 112 long.
  * Options beyond the paper (defaults = the paper): `correct_velocity=False` (a 7-d action of
    position corrections, a_v = 0), `a_max_scale_q` (per-joint factor on a_max,q),
    `err_scale_mult` (a factor on the Δp_o scales, so that a payload's sag does not saturate).

Reward (Eq. 2-4), computed against the UNCORRECTED reference at t+1:
    e_q = Σ_j |q_o^j(t+1) - q_r^j(t+1)| (L1; 'l2': sqrt of the sum of squares), e_v alike,
    r = ω K(e_q, l_q) + (1 - ω) K(e_v, l_v) - action_cost · mean(|a|/a_max),
    K(x, l) = 2 / (e^{xl} + e^{-xl}) = 1/cosh(xl), evaluated as 2e^{-|x|l} / (1 + e^{-2|x|l}).
With action_cost = 0 (default, the paper) r is in [0, 1].
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import Any, Mapping

import flax.struct
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts
from srcp_jax import configs

NUM_JOINTS = baxter_facts.NUM_JOINTS
POINT_SIZE = 2 * NUM_JOINTS  # p = [q, qd]
ACTION_SIZE = 2 * NUM_JOINTS  # a = [a_q, a_v]
OBS_SIZE = 8 * POINT_SIZE  # 112

_OBS_ORDER = ("p_o_tm2", "a_tm2", "p_o_tm1", "a_tm1", "p_o_t", "dp_o_t", "p_r_tp1", "p_r_tp2")
OBS_SLICES: dict[str, slice] = {
    name: slice(i * POINT_SIZE, (i + 1) * POINT_SIZE) for i, name in enumerate(_OBS_ORDER)
}
# Within each 14-block: first 7 = positions (or a_q), last 7 = velocities (or a_v).
Q_PART = slice(0, NUM_JOINTS)
V_PART = slice(NUM_JOINTS, 2 * NUM_JOINTS)

_REWARD_NORMS = ("l1", "l2")
_PER_JOINT_FIELDS = ("q_lower", "q_upper", "qd_limit", "qdd_limit", "err_q_scale", "err_v_scale", "a_max_scale_q",
                     "base_kp", "base_ki")
_BROADCAST_FIELDS = ("base_kp", "base_ki")  # a single number means the same value on every joint
_BOOL_FIELDS = ("use_filter", "include_delta", "include_history", "correct_velocity")
_STR_FIELDS = ("reward_norm",)


def _joint_tuple(x) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1))


def _f(x) -> jnp.ndarray:
    """A strongly typed array of the default float dtype (no weak types -> no recompiles)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MDPConfig:
    """Everything that defines the MDP. Frozen and hashable (tuples of floats), so it can be a
    static jit argument; saved as JSON next to every checkpoint (`to_dict` / `from_dict`)."""

    dt: float = 0.05
    q_lower: tuple[float, ...] = _joint_tuple(baxter_facts.Q_LOWER)
    q_upper: tuple[float, ...] = _joint_tuple(baxter_facts.Q_UPPER)
    qd_limit: tuple[float, ...] = _joint_tuple(baxter_facts.QD_LIMIT)
    qdd_limit: tuple[float, ...] = _joint_tuple(baxter_facts.QDD_LIMIT)
    a_max_factor: float = 0.95
    filter_cutoff_hz: float = 4.0
    use_filter: bool = True
    # ±(μ_j + 3σ_j) interval of the state's error terms Δq, Δq̇. The defaults are PLACEHOLDERS
    # (0.1 rad, 0.3 rad/s per joint), replaced by baseline statistics via
    # `MDPConfig.with_error_stats(mu_q, sd_q, mu_v, sd_v)`.
    # μ+3σ of the vendor baseline's |Δq|, |Δq̇| on 100 TRAINING trajectories, default hidden seed:
    # `python experiments/baseline_stats.py` -> results/baseline_error_stats.json (rounded to 1e-4).
    err_q_scale: tuple[float, ...] = (0.0830, 0.0341, 0.0299, 0.0222, 0.0171, 0.0153, 0.0135)
    err_v_scale: tuple[float, ...] = (0.2023, 0.0665, 0.0737, 0.0470, 0.0380, 0.0301, 0.0270)
    # Every scaled state term is clipped to [-obs_clip, obs_clip] (1.0: the paper's [-1, 1]).
    obs_clip: float = 1.0
    omega: float = 0.75
    l_q: float = 32.0
    l_v: float = 7.0
    reward_norm: str = "l1"  # 'l1' (paper) or 'l2' (ablation)
    action_cost: float = 0.0  # ablation: r -= action_cost * mean(|a_applied| / a_max)
    # option beyond the paper: r -= action_rate_cost * mean(|a(t) - a(t-1)| / a_max) (applied corrections)
    action_rate_cost: float = 0.0
    include_delta: bool = True  # ablation: False zeros the Δp_o slot
    include_history: bool = True  # ablation: False zeros the p_o(t-2), a(t-2), p_o(t-1), a(t-1) slots
    # Options beyond the paper (defaults are the paper's MDP):
    # False: the policy outputs the 7 position corrections only (u is 7-d, a_v = 0).
    correct_velocity: bool = True
    # per-joint factor on a_max,q (e.g. smaller bounds on the wrists, whose errors are small).
    a_max_scale_q: tuple[float, ...] = (1.0,) * NUM_JOINTS
    # factor on err_q_scale / err_v_scale, so that Δp_o does not saturate under a payload.
    err_scale_mult: float = 1.0
    # Residual option: a PI law on Δq (gains per joint, `pi_law_step`) runs inside the action path
    # and the policy's correction, scaled by residual_scale, is added to it; the sum keeps the
    # ±a_max bound. Zero gains (the paper): no base law.
    base_kp: tuple[float, ...] = (0.0,) * NUM_JOINTS
    base_ki: tuple[float, ...] = (0.0,) * NUM_JOINTS
    residual_scale: float = 1.0

    def __post_init__(self):
        # Coerce (lists from JSON, numpy arrays) to hashable tuples of floats / floats.
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in _PER_JOINT_FIELDS:
                try:
                    v = _joint_tuple(v)
                    if f.name in _BROADCAST_FIELDS and len(v) == 1:
                        v = v * NUM_JOINTS
                except (TypeError, ValueError) as e:
                    raise TypeError(f"MDPConfig.{f.name} must be a sequence of numbers, got {v!r}") from e
            elif f.name in _BOOL_FIELDS:
                if not isinstance(v, (bool, np.bool_)):
                    raise TypeError(f"MDPConfig.{f.name} must be a bool, got {v!r}")
                v = bool(v)
            elif f.name in _STR_FIELDS:
                if not isinstance(v, str):
                    raise TypeError(f"MDPConfig.{f.name} must be a str, got {v!r}")
            else:
                if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise TypeError(f"MDPConfig.{f.name} must be a number, got {v!r}")
                v = float(v)
            object.__setattr__(self, f.name, v)
        self._validate()

    def _validate(self):
        errs = []
        for name in _PER_JOINT_FIELDS:
            v = getattr(self, name)
            if len(v) != NUM_JOINTS:
                errs.append(f"{name} must have {NUM_JOINTS} entries (one per joint), got {len(v)}")
            if not all(math.isfinite(x) for x in v):
                errs.append(f"{name} must be finite, got {v}")
        if not errs:
            bad = [j for j in range(NUM_JOINTS) if not self.q_lower[j] < self.q_upper[j]]
            if bad:
                errs.append(f"q_lower must be < q_upper for every joint; violated at joints {bad}")
            for name in ("qd_limit", "qdd_limit", "err_q_scale", "err_v_scale", "a_max_scale_q"):
                bad = [j for j, x in enumerate(getattr(self, name)) if not x > 0]
                if bad:
                    errs.append(f"{name} must be > 0 for every joint; violated at joints {bad}")
        for name in ("base_kp", "base_ki"):
            bad = [j for j, x in enumerate(getattr(self, name)) if not x >= 0]
            if bad:
                errs.append(f"{name} must be >= 0 for every joint; violated at joints {bad}")
        for name in ("dt", "a_max_factor", "filter_cutoff_hz", "obs_clip", "l_q", "l_v", "err_scale_mult",
                     "residual_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                errs.append(f"{name} must be a finite number > 0, got {v}")
        if self.dt > 0 and self.filter_cutoff_hz > 0:
            nyquist = 0.5 / self.dt
            if not self.filter_cutoff_hz < nyquist:
                errs.append(
                    f"filter_cutoff_hz={self.filter_cutoff_hz} must be below the Nyquist frequency "
                    f"1/(2 dt) = {nyquist} Hz"
                )
        if not 0.0 <= self.omega <= 1.0:
            errs.append(f"omega must be in [0, 1], got {self.omega}")
        for name in ("action_cost", "action_rate_cost"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                errs.append(f"{name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.reward_norm not in _REWARD_NORMS:
            errs.append(f"reward_norm must be one of {_REWARD_NORMS}, got {self.reward_norm!r}")
        if errs:
            raise ValueError("invalid MDPConfig: " + "; ".join(errs))

    # -- derived configs ------------------------------------------------------------------------
    def with_error_stats(self, mu_q, sd_q, mu_v, sd_v) -> "MDPConfig":
        """Replace the error-term scales by μ + 3σ of the baseline's per-joint errors
        (|Δq| and |Δq̇| measured while the baseline executes random trajectories)."""
        mu_q, sd_q, mu_v, sd_v = (np.asarray(x, dtype=np.float64).reshape(-1) for x in (mu_q, sd_q, mu_v, sd_v))
        return dataclasses.replace(
            self, err_q_scale=_joint_tuple(mu_q + 3.0 * sd_q), err_v_scale=_joint_tuple(mu_v + 3.0 * sd_v)
        )

    # -- serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (per-joint tuples become lists). Options beyond the paper are written
        only where they differ from the paper's value, so the paper configuration keeps the hash
        it had before the options existed."""
        return configs.to_dict(self, omit_defaults=OPTION_FIELDS)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MDPConfig":
        """Inverse of `to_dict`. Every field must be present and no other key is accepted, except
        the options beyond the paper (`OPTION_FIELDS`): configs saved before they existed get the
        paper's values."""
        return configs.from_dict(cls, d, required=True, optional=OPTION_FIELDS)

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): what `config_hash` hashes."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def config_hash(self) -> str:
        """First 12 hex digits of the sha256 of the canonical JSON; stable across processes."""
        return hashlib.sha256(self.to_json().encode("utf-8")).hexdigest()[:12]

    def check_compatible(self, other: "MDPConfig") -> None:
        """Raise ValueError naming every field in which `other` differs (e.g. a checkpoint's
        config against the env's)."""
        if not isinstance(other, MDPConfig):
            raise TypeError(f"check_compatible expects an MDPConfig, got {type(other).__name__}")
        a, b = dataclasses.asdict(self), dataclasses.asdict(other)
        diffs = [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if a[k] != b[k]]
        if diffs:
            raise ValueError(f"incompatible MDPConfig ({len(diffs)} differing fields): " + "; ".join(diffs))


# ----------------------------------------------------------------------------------------------
# Action bounds and scaling
# ----------------------------------------------------------------------------------------------


OPTION_FIELDS = ("correct_velocity", "a_max_scale_q", "err_scale_mult", "base_kp", "base_ki", "residual_scale",
                 "action_rate_cost")


def has_base_law(cfg: MDPConfig) -> bool:
    """Whether the residual option's PI base law is on (some base gain > 0)."""
    return any(cfg.base_kp) or any(cfg.base_ki)


def pi_integral_bound(ki, a_max_q):
    """Per-joint clamp of the PI integral: a_max,q / k_i (inf where k_i = 0)."""
    ki, a_max_q = jnp.asarray(ki), jnp.asarray(a_max_q)
    return jnp.where(ki > 0, a_max_q / jnp.where(ki > 0, ki, 1.0), jnp.inf)


def pi_law_step(kp, ki, integral, dq, a_max_q):
    """One step of the PI law on the position error (srcp_jax/pi_law.py explains it):
    I(t) = clip(I(t-1) + Δq(t), ±a_max,q / k_i), a_q(t) = -k_p Δq(t) - k_i I(t); all (7,)."""
    b = pi_integral_bound(ki, a_max_q)
    integral = jnp.clip(integral + dq, -b, b)
    return integral, -kp * dq - ki * integral


def action_dim(cfg: MDPConfig) -> int:
    """Size of the policy's raw action u: 14 (paper), or 7 without velocity corrections."""
    return ACTION_SIZE if cfg.correct_velocity else NUM_JOINTS


def expand_action(cfg: MDPConfig, u: jnp.ndarray) -> jnp.ndarray:
    """A 7-d u (position corrections only) -> the 14-d u with u_v = 0.5 (zero velocity
    correction); a 14-d u is returned as is, with u_v set to 0.5 when velocity correction is off."""
    u = _f(u)
    if u.shape[-1] == NUM_JOINTS:
        return jnp.concatenate([u, jnp.full(u.shape[:-1] + (NUM_JOINTS,), 0.5, u.dtype)], axis=-1)
    if u.shape[-1] != ACTION_SIZE:
        raise ValueError(f"action must have {NUM_JOINTS} or {ACTION_SIZE} entries, got shape {u.shape}")
    if not cfg.correct_velocity:
        u = u.at[..., V_PART].set(0.5)
    return u


def a_max(cfg: MDPConfig) -> jnp.ndarray:
    """(14,) action bound: [0.95 q̇_lim dt/2 · a_max_scale_q (7), 0.95 q̈_lim dt/2 (7)]."""
    k = cfg.a_max_factor * cfg.dt / 2.0
    return _f(np.concatenate([np.asarray(cfg.qd_limit) * np.asarray(cfg.a_max_scale_q),
                              np.asarray(cfg.qdd_limit)]) * k)


def sanitize(u: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Replace NaN entries of the policy output u by 0.5 (zero correction) and clip to [0, 1].
    Returns (u_clean, had_nan) where had_nan is a scalar bool."""
    u = _f(u)
    bad = jnp.isnan(u)
    return jnp.clip(jnp.where(bad, 0.5, u), 0.0, 1.0), jnp.any(bad)


def scale_action(cfg: MDPConfig, u: jnp.ndarray) -> jnp.ndarray:
    """Policy output u in [0, 1]^14 (or ^7, see `expand_action`) -> correction (2u - 1) a_max in
    [-a_max, a_max]. NaN -> zero correction, out-of-range u clipped (`sanitize` flags the NaN)."""
    u, _ = sanitize(expand_action(cfg, u))
    return (2.0 * u - 1.0) * a_max(cfg)


def critic_action(u: jnp.ndarray) -> jnp.ndarray:
    """The action the critic sees: the raw policy sample u in [0, 1]^14 mapped to [-1, 1]."""
    return 2.0 * u - 1.0


# ----------------------------------------------------------------------------------------------
# Low-pass filter
# ----------------------------------------------------------------------------------------------


def filter_alpha(cfg: MDPConfig) -> float:
    """α of y <- y + α (x - y) with gain exactly 1/√2 at filter_cutoff_hz (closed form, see the
    module docstring): α = c - 1 + sqrt(c² - 4c + 3), c = cos(2π f_c dt)."""
    c = math.cos(2.0 * math.pi * cfg.filter_cutoff_hz * cfg.dt)
    return c - 1.0 + math.sqrt(c * c - 4.0 * c + 3.0)


def filter_init(cfg: MDPConfig) -> jnp.ndarray:
    """Filter state at the start of an episode: zero correction."""
    del cfg
    return jnp.zeros((ACTION_SIZE,), dtype=jnp.result_type(float))


def filter_step(cfg: MDPConfig, y_prev: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """One filter step on the scaled action x; output clipped to ±a_max (identity + clip when
    use_filter is False)."""
    x = _f(x)
    if cfg.use_filter:
        y = y_prev + filter_alpha(cfg) * (x - y_prev)
    else:
        y = x
    am = a_max(cfg)
    return jnp.clip(y, -am, am)


# ----------------------------------------------------------------------------------------------
# Corrected reference
# ----------------------------------------------------------------------------------------------


def correct_reference(
    cfg: MDPConfig,
    q_r_next: jnp.ndarray,
    qd_r_next: jnp.ndarray,
    a_filt: jnp.ndarray,
    qf_prev: jnp.ndarray,
    qdf_prev: jnp.ndarray,
) -> tuple[jnp.ndarray, jnp.ndarray, dict[str, jnp.ndarray]]:
    """q_f = q_r(t+1) + a_q, q̇_f = q̇_r(t+1) + a_v, clipped to joint / velocity limits, to the
    velocity / acceleration limits of the finite differences from the previous corrected point,
    then to the joint / velocity limits again. info: `clipped_q`, `clipped_v` (7,) bool (some
    clip changed the value) and `a_effective` (14,) = [q_f - q_r, q̇_f - q̇_r]."""
    q_r_next, qd_r_next, a_filt = _f(q_r_next), _f(qd_r_next), _f(a_filt)
    lo, hi = _f(cfg.q_lower), _f(cfg.q_upper)
    vlim, alim = _f(cfg.qd_limit), _f(cfg.qdd_limit)
    q_raw = q_r_next + a_filt[Q_PART]
    v_raw = qd_r_next + a_filt[V_PART]

    q = jnp.clip(q_raw, lo, hi)
    v = jnp.clip(v_raw, -vlim, vlim)
    dq_max = vlim * cfg.dt
    dv_max = alim * cfg.dt
    q = jnp.clip(q, qf_prev - dq_max, qf_prev + dq_max)
    v = jnp.clip(v, qdf_prev - dv_max, qdf_prev + dv_max)
    q = jnp.clip(q, lo, hi)
    v = jnp.clip(v, -vlim, vlim)

    info = {
        "clipped_q": q != q_raw,
        "clipped_v": v != v_raw,
        "a_effective": jnp.concatenate([q - q_r_next, v - qd_r_next]),
    }
    return q, v, info


@flax.struct.dataclass
class ControlCarry:
    """What the action path carries between control steps."""

    y: jnp.ndarray  # (14,) filter output = the correction applied at the last step
    qf_prev: jnp.ndarray  # (7,) last corrected reference position
    qdf_prev: jnp.ndarray  # (7,) last corrected reference velocity
    integral: jnp.ndarray  # (7,) the base law's error sum I(t-1) (stays 0 without a base law)


def carry_init(cfg: MDPConfig, q_r0: jnp.ndarray, qd_r0: jnp.ndarray) -> ControlCarry:
    """Episode start: zero filter state and base-law integral; the previous corrected point is
    the reference start p_r(0) (clipped to the limits so the clipping invariant holds from the
    first step)."""
    q0 = jnp.clip(_f(q_r0), _f(cfg.q_lower), _f(cfg.q_upper))
    v0 = jnp.clip(_f(qd_r0), -_f(cfg.qd_limit), _f(cfg.qd_limit))
    return ControlCarry(y=filter_init(cfg), qf_prev=q0, qdf_prev=v0, integral=jnp.zeros_like(q0))


def apply_action(
    cfg: MDPConfig,
    carry: ControlCarry,
    u: jnp.ndarray,
    q_r_next: jnp.ndarray,
    qd_r_next: jnp.ndarray,
    dq: jnp.ndarray | None = None,
) -> tuple[ControlCarry, jnp.ndarray, jnp.ndarray, jnp.ndarray, dict[str, jnp.ndarray]]:
    """scale -> filter -> correct. Returns (carry, q_f, q̇_f, a_applied, info); a_applied is the
    filtered, rescaled correction (what enters the state's a(t-1)); info is
    `correct_reference`'s plus `nan_action` (scalar bool: u contained NaN).

    dq (7,): the observed position error q_o(t) - q_r(t), needed only by the residual option's
    base law: then x_q = clip(a_base + residual_scale · (2u - 1) a_max, ±a_max) enters the filter,
    so u = 0.5 is exactly the PI law of srcp_jax/pi_law.py."""
    u_clean, had_nan = sanitize(expand_action(cfg, u))
    x = scale_action(cfg, u_clean)
    if cfg.residual_scale != 1.0:
        x = x * cfg.residual_scale
    integral = carry.integral
    if has_base_law(cfg):
        if dq is None:
            raise ValueError("apply_action: the MDPConfig has a base law (base_kp / base_ki > 0); pass dq")
        am_q = a_max(cfg)[Q_PART]
        integral, a_base = pi_law_step(_f(cfg.base_kp), _f(cfg.base_ki), integral, _f(dq), am_q)
        x = x.at[Q_PART].set(jnp.clip(a_base + x[Q_PART], -am_q, am_q))
    y = filter_step(cfg, carry.y, x)
    q_f, qd_f, info = correct_reference(cfg, q_r_next, qd_r_next, y, carry.qf_prev, carry.qdf_prev)
    info = dict(info, nan_action=had_nan)
    return ControlCarry(y=y, qf_prev=q_f, qdf_prev=qd_f, integral=integral), q_f, qd_f, y, info


# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------


@flax.struct.dataclass
class History:
    """Past observations and applied actions for Eq. 1."""

    p_o: jnp.ndarray  # (3, 14): rows p_o(t-2), p_o(t-1), p_o(t)
    a: jnp.ndarray  # (2, 14): rows a(t-2), a(t-1) (filtered, rescaled corrections)


def history_init(p_o0: jnp.ndarray) -> History:
    """At t = 0: p_o(-2) = p_o(-1) = p_o(0), a(-2) = a(-1) = 0."""
    p = _f(p_o0)
    return History(p_o=jnp.stack([p, p, p]), a=jnp.zeros((2, ACTION_SIZE), dtype=p.dtype))


def history_push(hist: History, p_o_new: jnp.ndarray, a_applied: jnp.ndarray) -> History:
    """After step t (action a(t) applied, p_o(t+1) observed): shift the window by one."""
    p_o = jnp.concatenate([hist.p_o[1:], _f(p_o_new)[None]], axis=0)
    a = jnp.concatenate([hist.a[1:], _f(a_applied)[None]], axis=0)
    return History(p_o=p_o, a=a)


def scale_point(cfg: MDPConfig, p: jnp.ndarray) -> jnp.ndarray:
    """p = [q, q̇] (14,) -> [2(q - lo)/(hi - lo) - 1, q̇/q̇_lim], clipped to ±obs_clip."""
    p = _f(p)
    lo, hi = _f(cfg.q_lower), _f(cfg.q_upper)
    s = jnp.concatenate([2.0 * (p[Q_PART] - lo) / (hi - lo) - 1.0, p[V_PART] / _f(cfg.qd_limit)])
    return jnp.clip(s, -cfg.obs_clip, cfg.obs_clip)


def scale_error(cfg: MDPConfig, dp: jnp.ndarray) -> jnp.ndarray:
    """Δp = [Δq, Δq̇] (14,) -> [Δq/err_q_scale, Δq̇/err_v_scale], clipped to ±obs_clip."""
    dp = _f(dp)
    m = cfg.err_scale_mult
    s = jnp.concatenate([dp[Q_PART] / (m * _f(cfg.err_q_scale)), dp[V_PART] / (m * _f(cfg.err_v_scale))])
    return jnp.clip(s, -cfg.obs_clip, cfg.obs_clip)


def scale_obs_action(cfg: MDPConfig, a: jnp.ndarray) -> jnp.ndarray:
    """Applied correction a (14,) -> a/a_max, clipped to ±obs_clip."""
    return jnp.clip(_f(a) / a_max(cfg), -cfg.obs_clip, cfg.obs_clip)


def make_obs(
    cfg: MDPConfig,
    hist: History,
    p_r_t: jnp.ndarray,
    p_r_next1: jnp.ndarray,
    p_r_next2: jnp.ndarray,
) -> jnp.ndarray:
    """The (112,) state s(t) of Eq. 1 from the history and p_r(t), p_r(t+1), p_r(t+2)."""
    p_o_t = hist.p_o[2]
    blocks = {
        "p_o_tm2": scale_point(cfg, hist.p_o[0]),
        "a_tm2": scale_obs_action(cfg, hist.a[0]),
        "p_o_tm1": scale_point(cfg, hist.p_o[1]),
        "a_tm1": scale_obs_action(cfg, hist.a[1]),
        "p_o_t": scale_point(cfg, p_o_t),
        "dp_o_t": scale_error(cfg, p_o_t - _f(p_r_t)),
        "p_r_tp1": scale_point(cfg, p_r_next1),
        "p_r_tp2": scale_point(cfg, p_r_next2),
    }
    if not cfg.include_history:
        for k in ("p_o_tm2", "a_tm2", "p_o_tm1", "a_tm1"):
            blocks[k] = jnp.zeros_like(blocks[k])
    if not cfg.include_delta:
        blocks["dp_o_t"] = jnp.zeros_like(blocks["dp_o_t"])
    return jnp.concatenate([blocks[k] for k in _OBS_ORDER])


def reference_window(
    q_ref: jnp.ndarray, qd_ref: jnp.ndarray, length: jnp.ndarray, t: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """p_r(t), p_r(t+1), p_r(t+2), each (14,), from padded (T_max, 7) arrays whose first
    `length` rows are valid. Indices are clamped to [0, length - 1]; past the end the last
    position is held with zero velocity."""
    q_ref, qd_ref = _f(q_ref), _f(qd_ref)
    out = []
    for k in range(3):  # static unroll
        i = t + k
        j = jnp.clip(i, 0, length - 1)
        v = jnp.where(i < length, qd_ref[j], jnp.zeros_like(qd_ref[j]))
        out.append(jnp.concatenate([q_ref[j], v]))
    return out[0], out[1], out[2]


# ----------------------------------------------------------------------------------------------
# Reward
# ----------------------------------------------------------------------------------------------


def kernel(x: jnp.ndarray, l: float) -> jnp.ndarray:
    """Logistic kernel K(x, l) = 2/(e^{xl} + e^{-xl}) = 1/cosh(xl), overflow-free form."""
    z = jnp.exp(-jnp.abs(_f(x) * l))
    return 2.0 * z / (1.0 + z * z)


def _norm(cfg: MDPConfig, e: jnp.ndarray) -> jnp.ndarray:
    if cfg.reward_norm == "l1":
        return jnp.sum(jnp.abs(e))
    return jnp.sqrt(jnp.sum(e * e))


def reward(
    cfg: MDPConfig,
    q_o_next: jnp.ndarray,
    qd_o_next: jnp.ndarray,
    q_r_next: jnp.ndarray,
    qd_r_next: jnp.ndarray,
    a_applied: jnp.ndarray | None = None,
    a_before: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
    """r(t) from the observation at t+1 against the UNCORRECTED reference at t+1.
    a_applied (14,) = a(t) is needed only when cfg.action_cost > 0 or cfg.action_rate_cost > 0,
    a_before (14,) = a(t-1) only for the latter. metrics: e_q, e_v, r_q, r_v, abs_err_q (7,),
    abs_err_v (7,)."""
    dq = _f(q_o_next) - _f(q_r_next)
    dv = _f(qd_o_next) - _f(qd_r_next)
    e_q, e_v = _norm(cfg, dq), _norm(cfg, dv)
    r_q, r_v = kernel(e_q, cfg.l_q), kernel(e_v, cfg.l_v)
    r = cfg.omega * r_q + (1.0 - cfg.omega) * r_v
    if cfg.action_cost > 0.0:
        if a_applied is None:
            raise ValueError("reward: cfg.action_cost > 0 needs a_applied")
        r = r - cfg.action_cost * jnp.mean(jnp.abs(_f(a_applied)) / a_max(cfg))
    if cfg.action_rate_cost > 0.0:
        if a_applied is None or a_before is None:
            raise ValueError("reward: cfg.action_rate_cost > 0 needs a_applied and a_before")
        r = r - cfg.action_rate_cost * jnp.mean(jnp.abs(_f(a_applied) - _f(a_before)) / a_max(cfg))
    metrics = {"e_q": e_q, "e_v": e_v, "r_q": r_q, "r_v": r_v, "abs_err_q": jnp.abs(dq), "abs_err_v": jnp.abs(dv)}
    return r, metrics


# ----------------------------------------------------------------------------------------------
# After the physics: reward, safety flags, next state (shared by every env backend)
# ----------------------------------------------------------------------------------------------

ABORT_NONE, ABORT_PATH, ABORT_LIMIT, ABORT_NONFINITE = 0, 1, 2, 3


def post_physics(cfg: MDPConfig, hist: History, t, q_ref, qd_ref, length, q, qd, q_true, finite, q_f,
                 a_applied, info, path_tolerance: float, limit_margin=None):
    """Everything an env does after its physics produced the reading for point t+1.

    q, qd: encoder reading (noisy); q_true: the true link angles the safety layer monitors;
    finite: whether the physics state is finite; q_f: the commanded (corrected) point.
    Aborts (terminal, no bootstrap) on non-finite state, |q_true - q_f| > path_tolerance, or a
    joint beyond its limits by more than `limit_margin` (None: no limit check); `truncated` marks
    the trajectory's end (bootstrapped). Returns (hist, obs, reward, terminal, truncated, metrics)."""
    _, p_r1, _ = reference_window(q_ref, qd_ref, length, t)
    r, rm = reward(cfg, q, qd, p_r1[:7], p_r1[7:], a_applied, hist.a[1])  # hist.a[1] = a(t-1)
    path = jnp.any(jnp.abs(q_true - q_f) > path_tolerance)
    if limit_margin is None:
        limit = jnp.bool_(False)
    else:
        lo, hi = _f(cfg.q_lower), _f(cfg.q_upper)
        limit = jnp.any((q_true < lo - limit_margin) | (q_true > hi + limit_margin))
    reason = jnp.where(~finite, ABORT_NONFINITE,
                       jnp.where(path, ABORT_PATH, jnp.where(limit, ABORT_LIMIT, ABORT_NONE))).astype(jnp.int32)
    terminal = reason > 0
    t1 = t + 1
    truncated = (t1 >= length - 1) & ~terminal
    # keep the state finite after a divergence (the episode is over anyway)
    q = jnp.where(finite, q, hist.p_o[2, :7])
    qd = jnp.where(finite, qd, hist.p_o[2, 7:])
    r = jnp.where(finite, r, 0.0).astype(jnp.float32)
    hist = history_push(hist, jnp.concatenate([q, qd]), a_applied)
    obs = make_obs(cfg, hist, *reference_window(q_ref, qd_ref, length, t1))
    clipped = jnp.mean(jnp.concatenate([info["clipped_q"], info["clipped_v"]]).astype(jnp.float32))
    metrics = {"e_q": rm["e_q"], "e_v": rm["e_v"], "abs_err_q": rm["abs_err_q"], "abs_err_v": rm["abs_err_v"],
               "abort_reason": reason, "clipped": clipped}
    return hist, obs, r, terminal, truncated, metrics
