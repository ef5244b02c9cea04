"""The learned-dynamics env: the paper's MDP on the neural coarse simulator (`srcp_jax.coarse_sim`).

Same interface and MDP as `MJXEnv` / `ToyEnv` (`obs_size`, `action_size`, `mdp_cfg`, `num_traj`,
`bank_len`, `reset(rng, traj=None)`, `step(state, u)`, `step_autoreset(state, u)`; the EnvState
fields of `ToyEnvState` minus the toy's `offset`), so `srcp_jax.training.pretrain` runs on it
unchanged. Per step, exactly as `MJXEnv.step`: `mdp.apply_action` (scale -> 4 Hz filter ->
corrected, clipped reference) gives the commanded point p_f(t+1); the model predicts
p_o(t+1) = f(p_o(t), p_f(t+1)); `mdp.reward` against the UNCORRECTED reference; safety abort on
the path tolerance |q_pred - q_f| > 0.35 rad, the joint limits (+ margin) or a non-finite
prediction (`terminal`); `truncated` when point L-1 is reached; history push; `mdp.make_obs`.
Every reset draws a fresh trajectory index from the on-device bank.

The model's state is the observation itself (no hidden physics state), so `q`, `qd` hold the
predicted reading. Reset: start at [q_r(0), 0] and roll the model `settle_steps` steps with the
command held at [q_r(0), 0] (the real robot's reset settles 0.3 s = 6 steps under the controller),
so episodes start at the model's settled pose. Optional Gaussian observation noise (encoder-like)
is added to what the policy sees, not to the model's state.
"""

from __future__ import annotations

from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import coarse_sim as cs
from srcp_jax import mdp
from srcp_jax.envs import common as _common

from srcp_jax.mdp import ABORT_LIMIT, ABORT_NONE, ABORT_NONFINITE, ABORT_PATH  # noqa: F401  (shared codes)


@flax.struct.dataclass
class LearnedEnvState:
    q: jnp.ndarray  # (7,) model state: predicted joint positions
    qd: jnp.ndarray  # (7,) predicted joint velocities
    carry: mdp.ControlCarry
    hist: mdp.History
    traj: jnp.ndarray  # () int32 index into the bank
    t: jnp.ndarray  # () int32
    obs: jnp.ndarray  # (112,)
    reward: jnp.ndarray
    terminal: jnp.ndarray  # safety abort
    truncated: jnp.ndarray  # trajectory end
    metrics: dict
    rng: jnp.ndarray


class LearnedEnv:
    """Static things only: the fitted model, configs and the trajectory bank on device."""

    obs_size = mdp.OBS_SIZE

    @property
    def action_size(self) -> int:
        """The policy's action size for this env's MDP (14, or 7 without velocity corrections)."""
        return mdp.action_dim(self.mdp_cfg)

    def __init__(self, model: cs.CoarseSim, bank_q: np.ndarray, bank_qd: np.ndarray, bank_len: np.ndarray,
                 mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(), path_tolerance: float = 0.35,
                 limit_margin: float = 0.02, settle_steps: int = 6, obs_noise_q: float = 0.0,
                 obs_noise_qd: float = 0.0):
        if settle_steps < 0:
            raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
        self.model, self.mdp_cfg = model, mdp_cfg
        self.path_tolerance, self.limit_margin = float(path_tolerance), float(limit_margin)
        self.settle_steps = int(settle_steps)
        self.obs_noise_q, self.obs_noise_qd = float(obs_noise_q), float(obs_noise_qd)
        self.bank_q, self.bank_qd, self.bank_len = _common.device_bank(bank_q, bank_qd, bank_len)
        self.num_traj = int(self.bank_q.shape[0])

    @classmethod
    def from_trajectory_set(cls, model: cs.CoarseSim, ts, **kw) -> "LearnedEnv":
        return cls(model, ts.q, ts.qd, ts.lengths, **kw)

    @classmethod
    def from_checkpoint(cls, path, ts, **kw) -> "LearnedEnv":
        return cls.from_trajectory_set(cs.load(path), ts, **kw)

    # ------------------------------------------------------------------ helpers
    def _ref(self, traj, t):
        return _common.bank_window(self, traj, t)

    def _encoders(self, rng, q, qd):
        return _common.encoder_noise(rng, q, qd, self.obs_noise_q, self.obs_noise_qd)

    # ------------------------------------------------------------------ API
    def reset(self, rng: jnp.ndarray, traj: Optional[jnp.ndarray] = None) -> LearnedEnvState:
        rng, k_traj, k_obs = jax.random.split(rng, 3)
        if traj is None:
            traj = jax.random.randint(k_traj, (), 0, self.num_traj)
        traj = jnp.asarray(traj, jnp.int32)
        p_r0, p_r1, p_r2 = self._ref(traj, 0)
        hold = jnp.concatenate([p_r0[:7], jnp.zeros(7, jnp.float32)])
        p = jax.lax.fori_loop(0, self.settle_steps, lambda _, p: self.model.predict(p, hold), hold)
        p = jnp.where(jnp.all(jnp.isfinite(p)), p, hold)
        q, qd = p[:7], p[7:]
        hist, carry, obs, metrics = _common.episode_start(self.mdp_cfg, *self._encoders(k_obs, q, qd), p_r0, p_r1, p_r2)
        return LearnedEnvState(q=q, qd=qd, carry=carry, hist=hist, traj=traj, t=jnp.int32(0), obs=obs,
                               reward=jnp.float32(0.0), terminal=jnp.bool_(False), truncated=jnp.bool_(False),
                               metrics=metrics, rng=rng)

    def step(self, state: LearnedEnvState, u: jnp.ndarray) -> LearnedEnvState:
        cfg = self.mdp_cfg
        rng, k_obs = jax.random.split(state.rng)
        t = state.t
        _, p_r1, _ = self._ref(state.traj, t)
        carry, q_f, qd_f, a_applied, info = mdp.apply_action(cfg, state.carry, u, p_r1[:7], p_r1[7:])
        p_next = self.model.predict(jnp.concatenate([state.q, state.qd]), jnp.concatenate([q_f, qd_f]))
        q_true, qd_true = p_next[:7], p_next[7:]
        q, qd = self._encoders(k_obs, q_true, qd_true)
        finite = jnp.all(jnp.isfinite(p_next))
        hist, obs, r, terminal, truncated, metrics = mdp.post_physics(
            cfg, state.hist, t, self.bank_q[state.traj], self.bank_qd[state.traj], self.bank_len[state.traj],
            q, qd, q_true, finite, q_f, a_applied, info, self.path_tolerance, self.limit_margin)
        t1 = t + 1
        q_true = jnp.where(finite, q_true, state.q)
        qd_true = jnp.where(finite, qd_true, state.qd)
        return state.replace(q=q_true, qd=qd_true, carry=carry, hist=hist, t=t1, obs=obs,
                             reward=r, terminal=terminal, truncated=truncated,
                             metrics=metrics, rng=rng)

    def step_autoreset(self, state: LearnedEnvState, u: jnp.ndarray):
        """step, then reset with a fresh trajectory where the episode ended (envs/common.py)."""
        return _common.step_autoreset(self, state, u)
