"""A policy distilled from a privileged teacher: ILC on TRAINING trajectories, run in the
policy's own raw-action space, cloned into the SAC actor (behaviour cloning).

ILC (`srcp_jax.ilc`) finds, per trajectory, a feed-forward correction by practising that
trajectory; it cannot be used on an unseen one. Here it is a teacher only:

1. `ilc_tape`: ILC's update law (P-type with lead, zero-phase Q-filter, bound, back-tracking
   after an abort) learns the policy's raw action tape u (T-1, 7) of one trajectory; each
   execution plays the tape through the policy's action path (`TapeCorrector`: base law if any,
   filter, bound, limit clip), so whatever the tape does, a policy can do.
2. `TapeCorrector` records the MDP state s(t) the policy would have seen at every step of the
   scored execution: the (s(t), u(t)) pairs are the teacher's data.
3. `bc_train`: maximises the Beta log-likelihood of u given s (one `lax.scan` of minibatch
   Adam steps); the result is an actor for `sac.SACAgent`, used by its mode like any policy,
   and a starting point for online SAC fine-tuning.
4. DAgger rounds (`student_states`): the student's mode runs the teacher's trajectories, and the
   states it visits are labelled with the teacher's tape at the same time step. Cloning the
   teacher's states alone is not enough: the action history in s(t) predicts the tape almost
   exactly, so the clone copies its own past actions and drifts once it leaves the teacher's
   states; the rounds teach it what to do there.

The teacher labels states by time, not by state: the student learns the teacher's correction
along each trajectory; what it does off it (a payload it never saw, another robot) is whatever
the network generalises to, and the tests of it are the evaluations.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from srcp_jax import evaluation as ev
from srcp_jax import ilc
from srcp_jax import mdp
from srcp_jax import policy as policy_lib
from srcp_jax.agents import sac
from srcp_jax.configs import Config

NJ = mdp.NUM_JOINTS
# The SRCP+ options both distillation CLIs start from (7-d action, a Beta that can concentrate,
# error scale x2); their --override settings come after these.
SRCP_PLUS_OVERRIDES = ("mdp.correct_velocity=false", "sac.beta_param_scale=300", "mdp.err_scale_mult=2")


def check_mdp(mdp_cfg: mdp.MDPConfig) -> None:
    """ValueError unless the MDP is one distillation supports (a 7-d action)."""
    if mdp_cfg.correct_velocity:
        raise ValueError("distillation needs mdp.correct_velocity=false (a 7-d action)")


def policy_bound(mdp_cfg: mdp.MDPConfig) -> np.ndarray:
    """(7,) the most the policy's own part of the q correction can be: a_max,q x residual_scale."""
    return np.asarray(mdp.a_max(mdp_cfg))[:NJ].astype(np.float64) * mdp_cfg.residual_scale


def tape_from_correction(mdp_cfg: mdp.MDPConfig, d, xp=np):
    """The policy's part of the correction d (..., 7), before the filter -> raw action u in [0, 1].
    xp: the array module (numpy on the robot, jax.numpy for a batch of env episodes)."""
    b = policy_bound(mdp_cfg)
    return xp.clip((xp.asarray(d) / b + 1.0) / 2.0, 0.0, 1.0)


def ilc_tape(mdp_cfg: mdp.MDPConfig, make_robot, q_ref: np.ndarray, qd_ref: np.ndarray, cfg: ilc.ILCConfig):
    """ILC in the policy's raw-action space: the same P-type law with lead, Q-filter, bound and
    back-tracking as `ilc.run_ilc`, but the learned signal d(t) is the policy's part of the
    correction at step t (before the filter and, with a base law, added to it), played by a
    `TapeCorrector`, so the teacher acts through exactly the student's action path. Step t
    commands point t+1, so d(t) learns from e(t + 1 + lead); |d| <= bound_scale x `policy_bound`.
    Returns (u tape (T-1, 7) of the scored execution, its TapeCorrector (states in .obs), its
    log, Σ errors (rad) of executions 0..K)."""
    check_mdp(mdp_cfg)
    q_ref, qd_ref = np.asarray(q_ref, float), np.asarray(qd_ref, float)
    T = q_ref.shape[0]
    b = cfg.bound_scale * policy_bound(mdp_cfg)
    d = np.zeros((T - 1, NJ))
    last_ok, gain, sums = None, 1.0, []
    for k in range(cfg.iterations + 1):
        u = tape_from_correction(mdp_cfg, d)
        tape = TapeCorrector(mdp_cfg, u)
        log = ev.run_reference(make_robot(), q_ref, qd_ref, tape)
        sums.append(ilc.sum_error(log))
        if k == cfg.iterations:
            break
        if log.aborted:
            gain *= cfg.abort_gain_factor
            base = last_ok if last_ok is not None else (d, log)
        else:
            last_ok = base = (d, log)
        e = ilc._shift(ilc.tracking_errors(base[1])[0], 1 + cfg.lead)[: T - 1]
        d = np.clip(ilc.q_filter(base[0] + gain * np.asarray(cfg.gain_q) * e, cfg.q_cutoff_hz, cfg.dt), -b, b)
    return u, tape, log, sums


@functools.lru_cache(maxsize=8)
def _tape_step(mdp_cfg: mdp.MDPConfig):
    @jax.jit
    def step(hist, carry, a_prev, p_o, first, q_ref, qd_ref, length, t, u):
        p_o = jnp.asarray(p_o, jnp.float32)
        hist = jax.lax.cond(first, lambda: mdp.history_init(p_o), lambda: mdp.history_push(hist, p_o, a_prev))
        p_r_t, p_r1, p_r2 = mdp.reference_window(q_ref, qd_ref, length, t)
        obs = mdp.make_obs(mdp_cfg, hist, p_r_t, p_r1, p_r2)
        carry, q_f, qd_f, a_applied, _ = mdp.apply_action(mdp_cfg, carry, u, p_r1[:NJ], p_r1[NJ:],
                                                          p_o[:NJ] - p_r_t[:NJ])
        return hist, carry, a_applied, obs, q_f, qd_f

    return step


class TapeCorrector:
    """`evaluation.run_reference` corrector that plays a raw action tape u (T-1, 7) through the
    MDP's action path (filter, bound, limit clip) and records each step's state s(t) in `obs`."""

    def __init__(self, mdp_cfg: mdp.MDPConfig, u_tape: np.ndarray):
        check_mdp(mdp_cfg)
        self.mdp_cfg, self.u = mdp_cfg, np.asarray(u_tape, np.float32)
        self._step = _tape_step(mdp_cfg)
        self.obs: list[np.ndarray] = []

    def __call__(self, t, reading, q_ref, qd_ref):
        if t == 0:
            if self.u.shape != (len(q_ref) - 1, NJ):
                raise ValueError(f"tape of shape {self.u.shape} for a trajectory of {len(q_ref)} points")
            self._ref = policy_lib.padded_reference(q_ref, qd_ref)
            self._carry = mdp.carry_init(self.mdp_cfg, self._ref[0][0], self._ref[1][0])
            self._hist = mdp.history_init(jnp.zeros(2 * NJ, jnp.float32))
            self._a = jnp.zeros(2 * NJ, jnp.float32)
            self.obs = []
        p_o = np.concatenate([reading.q, reading.qd]).astype(np.float32)
        if not np.all(np.isfinite(p_o)):  # a missing reading holds the last one, as the policy does
            p_o = np.asarray(self._hist.p_o[2])
        self._hist, self._carry, self._a, obs, q_f, qd_f = self._step(
            self._hist, self._carry, self._a, p_o, np.bool_(t == 0), *self._ref, np.int32(t), self.u[t])
        self.obs.append(np.asarray(obs))
        return np.asarray(q_f, np.float64), np.asarray(qd_f, np.float64)


def student_states(actor_params, sac_cfg: sac.SACConfig, mdp_cfg: mdp.MDPConfig, make_robot, q_ref, qd_ref):
    """Run the policy's mode on one trajectory: (the states it saw (n, 112), the log); n is the
    number of steps whose action was sent (fewer than T-1 after an abort)."""
    corr = policy_lib.ReferenceCorrector(actor_params, sac_cfg, mdp_cfg, record_states=True)
    log = ev.run_reference(make_robot(), q_ref, qd_ref, corr)
    return np.stack(corr.states)[: log.n_reached - 1], log


@dataclasses.dataclass(frozen=True)
class BCConfig(Config):
    """Behaviour cloning of the tape (Adam on the mean negative Beta log-likelihood)."""

    steps: int = 60_000
    batch_size: int = 256
    lr: float = 3e-4
    u_eps: float = 1e-3  # targets are clipped to [u_eps, 1 - u_eps] (a bound itself has no density)
    seed: int = 0

    def __post_init__(self):
        for name in ("steps", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"BCConfig.{name} must be a positive int, got {v!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"BCConfig.lr must be > 0, got {self.lr!r}")
        if not 0.0 < self.u_eps < 0.5:
            raise ValueError(f"BCConfig.u_eps must be in (0, 0.5), got {self.u_eps!r}")


def bc_loss(actor_params, sac_cfg: sac.SACConfig, obs, u, u_eps: float):
    """Mean over the batch of -log Beta(u | s) (summed over the action dims)."""
    dist = sac.apply_policy(sac_cfg, actor_params, obs)
    return -jnp.mean(dist.log_prob(jnp.clip(u, u_eps, 1.0 - u_eps)))


def mode_error(actor_params, sac_cfg: sac.SACConfig, obs, u):
    """Mean |mode(s) - u| per action dim, in units of u (1 = the whole ±a_max range / 2)."""
    return jnp.mean(jnp.abs(sac.act(actor_params, obs, None, deterministic=True, cfg=sac_cfg) - u), axis=0)


@functools.partial(jax.jit, static_argnames=("sac_cfg", "bc_cfg"))
def bc_train(actor_params, obs, u, n=None, *, sac_cfg: sac.SACConfig, bc_cfg: BCConfig):
    """`bc_cfg.steps` Adam steps on random minibatches of (obs (N, 112), u (N, 7)), drawn from the
    first n rows (default all; a traced n lets a growing buffer of fixed capacity reuse one compile).
    Returns (actor_params, per-step losses)."""
    opt = optax.adam(bc_cfg.lr)
    n = obs.shape[0] if n is None else n

    def body(carry, key):
        params, opt_state = carry
        idx = jax.random.randint(key, (bc_cfg.batch_size,), 0, n)
        loss, g = jax.value_and_grad(bc_loss)(params, sac_cfg, obs[idx], u[idx], bc_cfg.u_eps)
        upd, opt_state = opt.update(g, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state), loss

    keys = jax.random.split(jax.random.PRNGKey(bc_cfg.seed), bc_cfg.steps)
    (params, _), losses = jax.lax.scan(body, (actor_params, opt.init(actor_params)), keys)
    return params, losses
