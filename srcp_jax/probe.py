"""Probe a reference-correction law over the states it visits: its feedback gains, how much of a
constant bias it lets through, and the statistics of its actions.

A law is probed through a u-function `u_fn(obs, aux) -> u` from the 112-d MDP state to the raw
action u in [0, 1]^A (A = 14, or 7 for a q-only policy; the q part is always u[:7]); `aux` is
state the law keeps outside s(t) (the PI integral; None for a policy), held fixed when
differentiating. The probed correction is the q part before the filter, a_q = (2u - 1) a_max,q.

Feedback derivatives at a state (per joint j, from one `jax.jacrev` of u_fn w.r.t. obs, turned
into physical units by the slopes of the state's own scaling functions, `state_scales`; they are
taken w.r.t. the state entry, so where that entry is clipped at ±obs_clip the physical derivative
is 0 instead):
  * d_aq_d_dq[j]     = ∂a_q,j/∂Δq_j = 2 a_max,j ∂u_j/∂s[dp_o_t][j] · ∂s/∂Δq_j  (rad/rad;
    ∂s/∂Δq_j = 1/err_q_scale_j from `mdp.scale_error`)
  * d_aq_d_aq_prev[j] = ∂a_q,j/∂a_q,j(t-1) = 2 a_max,j ∂u_j/∂s[a_tm1][j] / a_max,j (dimensionless;
    a(t-1) is the applied, filtered correction, entered as a/a_max by `mdp.scale_obs_action`)
  * d_aq_d_qo[j]     = the total derivative w.r.t. the reading q_o,j(t), which enters both the
    Δq slot and p_o(t) (`mdp.scale_point`, 2/(hi - lo)): what a change of the encoder reading does
  * cross (7, 7)     = ∂a_q,i/∂Δq_j (off-diagonal: coupling between joints)
For a residual MDP (`mdp.MDPConfig.base_kp` / `base_ki`) the derivatives are those of the
policy's part, residual_scale (2u - 1) a_max,q; the base law adds -(k_p + k_i) per step to
∂a_q/∂Δq where its integral is not clamped.
For the PI law (`pi_u_fn`), hold='integral' feeds I(t) as aux, so ∂a_q/∂Δq = -k_p exactly (the
proportional gain); hold='previous' feeds I(t-1), so the one-step derivative is -(k_p + k_i)
(Δq(t) also enters I(t); -k_p alone where the anti-windup clamp is active); both give
∂a_q/∂a_q(t-1) = 0 (the law does not read a(t-1)). Where u is clipped to a bound the derivative is
0, so over visited states the median, not the mean, is the gain of the unsaturated law.

Bias pass-through (`pass_through`): the least-squares slope, per joint, of the corrected error on
the uncorrected error across K paired cases, f_j = Σ_k e_kj(corr) e_kj(base) / Σ_k e_kj(base)²
(0: the bias is removed, 1: it passes unchanged, 1/(1 + k_p) for a P law on a plant with unit
static gain). The cases are either trajectories (e = mean signed error Δq over the trajectory,
or its change from 0 kg to 0.9 kg: the payload as the injected bias) or static holds (the
reference held at a pose; e = mean signed error over the last part of the hold).

Action statistics: per-dimension entropy of the Beta policy (nats; `distributions.beta_entropy`),
the fraction of components within `bound_tol` of a bound (u < 0.01 or u > 0.99) for the mode and
for one sample per state, and the mean |mode - mean| per dimension.

Rollout helpers at the end drive a robot through `evaluation.run_reference` and keep the visited
states; `RecordingCorrector` is the policy's own `ReferenceCorrector` that also keeps s(t) and u.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import evaluation as ev
from srcp_jax import mdp
from srcp_jax import pi_law
from srcp_jax import policy as policy_lib
from srcp_jax.agents import distributions, sac

NJ = mdp.NUM_JOINTS
DQ = slice(mdp.OBS_SLICES["dp_o_t"].start, mdp.OBS_SLICES["dp_o_t"].start + NJ)
A_TM1 = slice(mdp.OBS_SLICES["a_tm1"].start, mdp.OBS_SLICES["a_tm1"].start + NJ)
P_O_T = slice(mdp.OBS_SLICES["p_o_t"].start, mdp.OBS_SLICES["p_o_t"].start + NJ)
HOLDS = ("integral", "previous")


# ----------------------------------------------------------------------------------------------
# u-functions: obs (112,), aux -> u (A,)
# ----------------------------------------------------------------------------------------------


def state_scales(mdp_cfg: mdp.MDPConfig) -> dict[str, jnp.ndarray]:
    """Per joint (7,), the slope of a state entry w.r.t. its physical quantity, from the MDP's own
    scaling functions inside the clip range: 'dq' (Δq slot), 'p_o' (position slot), 'a' (a(t-1) slot)."""
    z = jnp.zeros(mdp.POINT_SIZE, jnp.float32)
    lo, hi = jnp.asarray(mdp_cfg.q_lower, jnp.float32), jnp.asarray(mdp_cfg.q_upper, jnp.float32)
    mid = jnp.concatenate([(lo + hi) / 2, jnp.zeros(NJ, jnp.float32)])
    slope = lambda f, x: jnp.diagonal(jax.jacfwd(lambda v: f(mdp_cfg, v))(x))[:NJ]  # noqa: E731
    return {"dq": slope(mdp.scale_error, z), "p_o": slope(mdp.scale_point, mid), "a": slope(mdp.scale_obs_action, z)}


def policy_u_fns(agent) -> dict[str, Callable]:
    """{'mode': u_fn, 'mean': u_fn} of a SAC agent's actor (aux ignored); reads only
    `agent.cfg` and `agent.actor_params`."""
    cfg, params = agent.cfg, agent.actor_params
    return {"mode": lambda obs, aux=None: sac.apply_policy(cfg, params, obs).mode(),
            "mean": lambda obs, aux=None: sac.apply_policy(cfg, params, obs).mean()}


def pi_u_fn(kp, ki, mdp_cfg: mdp.MDPConfig, hold: str = "integral") -> Callable:
    """The PI law as a u-function of the state: Δq read from the state's Δq slot (unscaled;
    the deployed law reads the raw Δq, the same wherever the slot is not clipped). aux = I(t)
    (hold='integral') or I(t-1) (hold='previous')."""
    if hold not in HOLDS:
        raise ValueError(f"hold must be one of {HOLDS}, got {hold!r}")
    kp = jnp.asarray(pi_law.gains_array(kp, "kp"), jnp.float32)
    ki = jnp.asarray(pi_law.gains_array(ki, "ki"), jnp.float32)
    am = mdp.a_max(mdp_cfg)
    s_dq = state_scales(mdp_cfg)["dq"]

    def u_fn(obs, aux):
        dq = obs[DQ] / s_dq
        if hold == "integral":
            a_q = -kp * dq - ki * aux
        else:
            a_q = pi_law.pi_step(kp, ki, aux, dq, am[mdp.Q_PART])[1]
        return pi_law.correction_to_u(a_q, am)

    return u_fn


# ----------------------------------------------------------------------------------------------
# Feedback derivatives
# ----------------------------------------------------------------------------------------------


def state_derivatives(mdp_cfg: mdp.MDPConfig, jac_u: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """Physical feedback derivatives (module docstring) from the Jacobian ∂u/∂obs (A, 112)."""
    am = mdp.a_max(mdp_cfg)[mdp.Q_PART] * mdp_cfg.residual_scale  # the policy's part of a residual MDP
    sc = state_scales(mdp_cfg)
    jq = jac_u[:NJ]  # rows of the q part
    cross = 2.0 * am[:, None] * jq[:, DQ] * sc["dq"][None, :]
    d_dq = jnp.diagonal(cross)
    d_po = 2.0 * am * jnp.diagonal(jq[:, P_O_T]) * sc["p_o"]
    return {"d_aq_d_dq": d_dq, "d_aq_d_aq_prev": 2.0 * am * jnp.diagonal(jq[:, A_TM1]) * sc["a"],
            "d_aq_d_qo": d_dq + d_po, "cross": cross}


def feedback_derivatives(mdp_cfg: mdp.MDPConfig, u_fn: Callable, obs, aux=None) -> dict[str, np.ndarray]:
    """`state_derivatives` at every state: obs (N, 112), aux (N, ...) or None -> arrays (N, 7)
    ('cross': (N, 7, 7))."""
    obs = jnp.asarray(obs, jnp.float32)
    if aux is None:
        f = jax.vmap(lambda o: state_derivatives(mdp_cfg, jax.jacrev(lambda x: u_fn(x, None))(o)))
        out = jax.jit(f)(obs)
    else:
        f = jax.vmap(lambda o, a: state_derivatives(mdp_cfg, jax.jacrev(lambda x: u_fn(x, a))(o)))
        out = jax.jit(f)(obs, jnp.asarray(aux, jnp.float32))
    return {k: np.asarray(v) for k, v in out.items()}


def describe(x: np.ndarray) -> dict[str, list]:
    """Per-column mean, SD, median, 5th and 95th percentile of (N, d) values."""
    x = np.asarray(x, np.float64)
    return {"mean": x.mean(0).tolist(), "sd": x.std(0).tolist(), "median": np.median(x, 0).tolist(),
            "p05": np.percentile(x, 5, 0).tolist(), "p95": np.percentile(x, 95, 0).tolist()}


def summarize_derivatives(d: dict[str, np.ndarray]) -> dict:
    out = {k: describe(d[k]) for k in ("d_aq_d_dq", "d_aq_d_aq_prev", "d_aq_d_qo")}
    out["cross_mean"] = np.asarray(d["cross"]).mean(0).tolist()
    out["n_states"] = int(d["d_aq_d_dq"].shape[0])
    return out


def saturated_fraction(mdp_cfg: mdp.MDPConfig, obs) -> list:
    """Per joint, the fraction of states whose Δq slot is clipped at ±obs_clip."""
    return (np.abs(np.asarray(obs)[:, DQ]) >= mdp_cfg.obs_clip * (1 - 1e-6)).mean(0).tolist()


# ----------------------------------------------------------------------------------------------
# Bias pass-through
# ----------------------------------------------------------------------------------------------


def pass_through(e_corr, e_base, min_rms: float = 1e-3) -> dict:
    """Slope of the corrected on the uncorrected error over K cases (module docstring).
    e_corr, e_base: (K, 7) in rad. Per joint `fraction` (None where the RMS uncorrected error is
    below min_rms: no bias to pass), `all_joints` pooled over joints, and the RMS errors."""
    ec, eb = np.asarray(e_corr, np.float64), np.asarray(e_base, np.float64)
    if ec.shape != eb.shape or ec.ndim != 2:
        raise ValueError(f"pass_through expects two (K, 7) arrays of equal shape, got {ec.shape}, {eb.shape}")
    num, den = (ec * eb).sum(0), (eb * eb).sum(0)
    rms_b = np.sqrt(den / ec.shape[0])
    frac = [float(n / d) if r >= min_rms else None for n, d, r in zip(num, den, rms_b)]
    return {"fraction": frac, "all_joints": float(num.sum() / den.sum()) if den.sum() > 0 else None,
            "rms_base_rad": rms_b.tolist(), "rms_corrected_rad": np.sqrt((ec * ec).mean(0)).tolist(),
            "n_cases": int(ec.shape[0])}


def mean_signed_error(log: ev.EpisodeLog, tail: Optional[int] = None) -> np.ndarray:
    """(7,) mean of q_o - q_r over the points 1 .. n_reached-1 (or the last `tail` of them)."""
    d = log.q_obs[1:log.n_reached] - log.q_ref[1:log.n_reached]
    if tail is not None:
        d = d[-tail:]
    return np.nanmean(d, 0)


def tail_sd(log: ev.EpisodeLog, tail: int) -> np.ndarray:
    """(7,) SD of q_o - q_r over the last `tail` points: near 0 at a steady state, large in a
    limit cycle (a steady error is meaningless there)."""
    d = log.q_obs[1:log.n_reached] - log.q_ref[1:log.n_reached]
    return np.nanstd(d[-tail:], 0)


# ----------------------------------------------------------------------------------------------
# Action statistics
# ----------------------------------------------------------------------------------------------


def at_bound(u, tol: float = 0.01) -> np.ndarray:
    """Per dimension, the fraction of rows of u (N, A) within tol of 0 or 1."""
    u = np.asarray(u)
    return ((u < tol) | (u > 1.0 - tol)).mean(0)


def policy_action_stats(agent, obs, key=None, bound_tol: float = 0.01) -> dict:
    """Entropy per dimension (Beta only), bound fractions (mode, and one sample per state drawn
    with `key`; None: no samples) and mean |mode - mean|, over the states obs (N, 112). Reads
    only `agent.cfg` and `agent.actor_params`."""
    dist = jax.jit(lambda o: sac.apply_policy(agent.cfg, agent.actor_params, o))(jnp.asarray(obs, jnp.float32))
    mode, mean = np.asarray(dist.mode()), np.asarray(dist.mean())
    sample = None if key is None else np.asarray(jax.jit(lambda d, k: d.sample(k))(dist, key))
    out = {"action_size": int(agent.cfg.action_size), "policy": agent.cfg.policy,
           "fraction_at_bound_mode": at_bound(mode, bound_tol).tolist(),
           "fraction_at_bound_sample": None if sample is None else at_bound(sample, bound_tol).tolist(),
           "mode_mean_abs_diff": np.abs(mode - mean).mean(0).tolist(), "bound_tol": bound_tol}
    if isinstance(dist, distributions.Beta):
        ent = np.asarray(distributions.beta_entropy(dist.alpha, dist.beta))
        out["entropy_nats_per_dim"] = ent.mean(0).tolist()
        out["entropy_nats_per_dim_sd"] = ent.std(0).tolist()
        out["alpha_mean"] = np.asarray(dist.alpha).mean(0).tolist()
        out["beta_mean"] = np.asarray(dist.beta).mean(0).tolist()
    else:
        out["entropy_nats_per_dim"] = None
    return out


def deterministic_action_stats(u, bound_tol: float = 0.01) -> dict:
    """The same fields for a deterministic law (mode = mean = sample; no entropy)."""
    b = at_bound(u, bound_tol).tolist()
    return {"action_size": int(np.asarray(u).shape[1]), "policy": "deterministic", "entropy_nats_per_dim": None,
            "fraction_at_bound_mode": b, "fraction_at_bound_sample": b,
            "mode_mean_abs_diff": [0.0] * int(np.asarray(u).shape[1]), "bound_tol": bound_tol}


# ----------------------------------------------------------------------------------------------
# Rollouts (drive a robot; not pure)
# ----------------------------------------------------------------------------------------------


class RecordingCorrector(policy_lib.ReferenceCorrector):
    """`policy.ReferenceCorrector` (the deployed path, unchanged) that also keeps each step's
    state s(t) and raw action u, taken from the policy step's own packed output."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.records: list[dict] = []
        inner = self._step

        def step(*a):
            res = inner(*a)
            out = policy_lib.unpack(np.asarray(res[3]))
            self.records.append({"obs": out["obs"], "u": out["u"]})
            return res

        self._step = step

    def trace(self) -> dict:
        return {k: np.stack([r[k] for r in self.records]) for k in ("obs", "u")}


def hold_reference(q0, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """A reference that holds pose q0 for n_points 20 Hz points (zero velocity)."""
    q0 = np.asarray(q0, float)
    return np.repeat(q0[None], n_points, 0), np.zeros((n_points, NJ))


def run_cases(robot, refs, corrector_factory=None):
    """Run each (q_ref, qd_ref) of refs on one robot; returns (logs, traces): traces[i] is the
    corrector's `trace()` (None for the baseline)."""
    logs, traces = [], []
    for q_ref, qd_ref in refs:
        corr = corrector_factory() if corrector_factory else None
        logs.append(ev.run_reference(robot, q_ref, qd_ref, corr))
        traces.append(corr.trace() if corr is not None else None)
    return logs, traces
