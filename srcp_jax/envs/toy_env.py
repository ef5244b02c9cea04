"""A cheap pure-JAX stand-in for the MJX env: FOR CPU TESTS AND SMOKE RUNS ONLY.

Vmapped MJX is pathologically slow on CPU (docs/platform_notes.md), so the training
loop's tests and CPU smoke runs use this env. It is an `envs.base.BankEnv` like `MJXEnv`: the
SAME interface (`envs.base.Env`), state fields, reset, step skeleton and MDP (`mdp.apply_action`,
`mdp.post_physics`, the history, `mdp.reference_window` over an on-device trajectory bank, the
same episode convention; `terminal` on a safety abort: path tolerance or a non-finite state, no
joint-limit abort). Only the physics differs. Nothing learned on it says anything about the robot.

Physics: a first-order lag per joint with an imperfect velocity feed-forward and a constant
per-joint offset (think of gravity sag), on the commanded (corrected) point q_f, q̇_f:

    q(t+1) = q(t) + k ⊙ (q_f - q(t)) + c ⊙ dt ⊙ q̇_f + b,      q̇(t+1) = (q(t+1) - q(t)) / dt,

with k in (0, 1) (lag), c = γ (1 - k), γ < 1 (feed-forward that under-compensates the lag) and b
the offset. Under the uncorrected reference the joint settles at q_r + b/k when at rest and lags
by (1 - k)(1 - γ) v dt per step while the reference moves at v; both are errors a policy can
learn to remove: the steady offset needs a_q ≈ -b/k (chosen well inside a_max,q = 0.0356 rad),
the lag a feed-forward that the state's p_r(t+1), p_r(t+2) make observable. Episodes start at
rest at q_r(0) + b/k (the settled pose under the uncorrected command, as the MJX env starts at
its static equilibrium). Optional per-episode randomisation multiplies b by U(1 - r, 1 + r), and
optional encoder noise is added to the observation.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax import configs
from srcp_jax import mdp
from srcp_jax.envs import common as _common
from srcp_jax.envs.base import BankEnv, EnvState, Physics

from srcp_jax.mdp import ABORT_LIMIT, ABORT_NONE, ABORT_NONFINITE, ABORT_PATH  # noqa: F401  (shared codes)


@dataclasses.dataclass(frozen=True)
class ToyDynamicsConfig(configs.Config):
    """Per-joint lag k, feed-forward fraction γ and steady-state offset e_ss = b/k (rad)."""

    lag: tuple = (0.55, 0.6, 0.65, 0.6, 0.7, 0.7, 0.75)
    feedforward: float = 0.6
    steady_offset: tuple = (0.012, -0.018, 0.008, 0.015, -0.01, 0.012, -0.006)
    offset_randomization: float = 0.0  # r: b *= U(1 - r, 1 + r) per episode
    encoder_noise_q: float = 0.0
    encoder_noise_qd: float = 0.0

    def __post_init__(self):
        for name in ("lag", "steady_offset"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != bf.NUM_JOINTS:
                raise ValueError(f"ToyDynamicsConfig.{name} needs {bf.NUM_JOINTS} values, got {len(v)}")
            object.__setattr__(self, name, v)
        if not all(0.0 < k <= 1.0 for k in self.lag):
            raise ValueError(f"ToyDynamicsConfig.lag must be in (0, 1], got {self.lag}")
        if not 0.0 <= self.feedforward <= 1.0:
            raise ValueError(f"ToyDynamicsConfig.feedforward must be in [0, 1], got {self.feedforward}")
        if not 0.0 <= self.offset_randomization < 1.0:
            raise ValueError("ToyDynamicsConfig.offset_randomization must be in [0, 1)")


@flax.struct.dataclass
class ToyEnvState(EnvState):
    """`EnvState` (the MDP side) plus the toy physics."""

    q: jnp.ndarray  # (7,) true joint positions
    qd: jnp.ndarray  # (7,) true joint velocities
    offset: jnp.ndarray  # (7,) this episode's b


class ToyEnv(BankEnv):
    """Static things only: configs and the trajectory bank on device (see the module docstring)."""

    State = ToyEnvState
    reset_keys = 2  # k_phys (offset randomisation), k_obs (encoder noise)
    limit_margin = None  # no joint-limit abort

    def __init__(self, bank_q: np.ndarray, bank_qd: np.ndarray, bank_len: np.ndarray,
                 mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(),
                 dynamics: ToyDynamicsConfig = ToyDynamicsConfig(),
                 path_tolerance: float = 0.35):
        self.mdp_cfg, self.dynamics, self.path_tolerance = mdp_cfg, dynamics, float(path_tolerance)
        self._set_bank(bank_q, bank_qd, bank_len)
        k = np.asarray(dynamics.lag, np.float32)
        self._k = jnp.asarray(k)
        self._c = jnp.asarray(dynamics.feedforward * (1.0 - k), jnp.float32)
        self._b = jnp.asarray(k * np.asarray(dynamics.steady_offset, np.float32))
        self._e_ss = jnp.asarray(np.asarray(dynamics.steady_offset, np.float32))

    @classmethod
    def from_trajectory_set(cls, ts, **kw) -> "ToyEnv":
        """Build from a `srcp_jax.trajectories.TrajectorySet`."""
        return cls(ts.q, ts.qd, ts.lengths, **kw)

    def _encoders(self, rng, q, qd):
        d = self.dynamics
        return _common.encoder_noise(rng, q, qd, float(d.encoder_noise_q), float(d.encoder_noise_qd))

    # ------------------------------------------------------------------ physics (BankEnv hooks)
    def reset_physics(self, traj, ref, k_phys, k_obs):
        """At rest at the settled pose q_r(0) + b/k of this episode's offset b."""
        r = self.dynamics.offset_randomization
        scale = jax.random.uniform(k_phys, (7,), minval=1.0 - r, maxval=1.0 + r) if r > 0 else jnp.ones(7)
        offset = self._b * scale
        q = ref[0][:7] + offset / self._k
        qd = jnp.zeros(7, jnp.float32)
        return {"q": q, "qd": qd, "offset": offset}, *self._encoders(k_obs, q, qd)

    def step_physics(self, state: ToyEnvState, q_f, qd_f) -> Physics:
        rng, k_obs = jax.random.split(state.rng)
        q_true = state.q + self._k * (q_f - state.q) + self._c * self.mdp_cfg.dt * qd_f + state.offset
        qd_true = (q_true - state.q) / self.mdp_cfg.dt
        q, qd = self._encoders(k_obs, q_true, qd_true)
        finite = jnp.all(jnp.isfinite(q_true)) & jnp.all(jnp.isfinite(qd_true))
        fields = {"q": jnp.where(finite, q_true, state.q), "qd": jnp.where(finite, qd_true, state.qd)}
        return Physics(fields, rng, q, qd, q_true, finite)


# ----------------------------------------------------------------------------------------------
# A cheap trajectory bank (numpy; no IK): random minimum-jerk moves through joint-space waypoints
# ----------------------------------------------------------------------------------------------


def toy_bank(n: int, seed: int = 0, *, n_waypoints: tuple = (2, 3), amplitude: float = 0.5,
             speed_fraction: float = 0.8, dt: float = 0.05, min_segment_s: float = 0.5):
    """(q, qd, lengths): n rest-to-rest minimum-jerk trajectories through `n_waypoints` random
    joint-space points within ±amplitude rad of the neutral pose (clipped 0.1 rad inside the limits),
    each segment's duration the smallest keeping |q̇| <= speed_fraction q̇_lim and |q̈| <= q̈_lim.
    Deterministic under `seed`. For the toy env only: the real banks come from
    `srcp_jax.trajectories` (workspace waypoints + IK)."""
    rng = np.random.default_rng(seed)
    lo, hi = bf.Q_LOWER + 0.1, bf.Q_UPPER - 0.1
    vmax, amax = speed_fraction * bf.QD_LIMIT, bf.QDD_LIMIT
    trajs = []
    for _ in range(n):
        k = int(rng.integers(n_waypoints[0], n_waypoints[1] + 1))
        pts = [np.clip(bf.NEUTRAL_Q + rng.uniform(-amplitude, amplitude, 7), lo, hi) for _ in range(k)]
        qs, vs = [pts[0][None]], [np.zeros((1, 7))]
        for a, b in zip(pts[:-1], pts[1:]):
            dq = np.abs(b - a)
            T = max(min_segment_s, float(np.max(1.875 * dq / vmax)), float(np.sqrt(np.max(5.7735 * dq / amax))))
            m = int(np.ceil(T / dt))
            T = m * dt
            tau = (np.arange(1, m + 1) / m)[:, None]
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
            qs.append(a + s * (b - a))
            vs.append(ds * (b - a))
        trajs.append((np.concatenate(qs), np.concatenate(vs)))
    lengths = np.array([t[0].shape[0] for t in trajs], np.int32)
    t_max = int(lengths.max())
    q = np.zeros((n, t_max, 7), np.float32)
    qd = np.zeros((n, t_max, 7), np.float32)
    for i, (tq, tv) in enumerate(trajs):
        q[i, : len(tq)], qd[i, : len(tq)] = tq, tv
        q[i, len(tq):] = tq[-1]
    return q, qd, lengths
