"""The learned-dynamics env: the paper's MDP on the neural coarse simulator (`srcp_jax.coarse_sim`).

An `envs.base.BankEnv` like `MJXEnv` / `ToyEnv` (same interface, state fields, reset and step
skeleton), so `srcp_jax.training.pretrain` runs on it unchanged. Per step, exactly as `MJXEnv.step`: `mdp.apply_action` (scale -> 4 Hz filter ->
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

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import coarse_sim as cs
from srcp_jax import mdp
from srcp_jax.envs import common as _common
from srcp_jax.envs.base import BankEnv, EnvState, Physics
from srcp_jax.mdp import ABORT_LIMIT, ABORT_NONE, ABORT_NONFINITE, ABORT_PATH  # noqa: F401  (shared codes)


@flax.struct.dataclass
class LearnedEnvState(EnvState):
    """`EnvState` (the MDP side) plus the model's state."""

    q: jnp.ndarray  # (7,) model state: predicted joint positions
    qd: jnp.ndarray  # (7,) predicted joint velocities


class LearnedEnv(BankEnv):
    """Static things only: the fitted model, configs and the trajectory bank on device."""

    State = LearnedEnvState
    reset_keys = 1  # k_obs (observation noise)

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
        self._set_bank(bank_q, bank_qd, bank_len)

    @classmethod
    def from_trajectory_set(cls, model: cs.CoarseSim, ts, **kw) -> "LearnedEnv":
        return cls(model, ts.q, ts.qd, ts.lengths, **kw)

    @classmethod
    def from_checkpoint(cls, path, ts, **kw) -> "LearnedEnv":
        return cls.from_trajectory_set(cs.load(path), ts, **kw)

    def _encoders(self, rng, q, qd):
        return _common.encoder_noise(rng, q, qd, self.obs_noise_q, self.obs_noise_qd)

    # ------------------------------------------------------------------ physics (BankEnv hooks)
    def reset_physics(self, traj, ref, k_obs):
        """The model rolled `settle_steps` steps with the command held at [q_r(0), 0]."""
        hold = jnp.concatenate([ref[0][:7], jnp.zeros(7, jnp.float32)])
        p = jax.lax.fori_loop(0, self.settle_steps, lambda _, p: self.model.predict(p, hold), hold)
        p = jnp.where(jnp.all(jnp.isfinite(p)), p, hold)
        q, qd = p[:7], p[7:]
        return {"q": q, "qd": qd}, *self._encoders(k_obs, q, qd)

    def step_physics(self, state: LearnedEnvState, q_f, qd_f) -> Physics:
        rng, k_obs = jax.random.split(state.rng)
        p_next = self.model.predict(jnp.concatenate([state.q, state.qd]), jnp.concatenate([q_f, qd_f]))
        q_true, qd_true = p_next[:7], p_next[7:]
        q, qd = self._encoders(k_obs, q_true, qd_true)
        finite = jnp.all(jnp.isfinite(p_next))
        fields = {"q": jnp.where(finite, q_true, state.q), "qd": jnp.where(finite, qd_true, state.qd)}
        return Physics(fields, rng, q, qd, q_true, finite)
