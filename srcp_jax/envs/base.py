"""The env contract, written once: what pretraining and evaluation call, the state every backend
shares, and the one 20 Hz step around a backend's physics.

`Env` (a Protocol) is what `srcp_jax.training.pretrain` and `srcp_jax.evaluation` rely on:
`obs_size`, `action_size`, `mdp_cfg`, `num_traj`, `bank_len` ((N,) valid points per bank
trajectory) and the pure functions `reset(rng, traj=None) -> EnvState`, `step(state, u) ->
EnvState`, `step_autoreset(state, u) -> (finished_step_state, continue_state)`. `u` is the
policy's raw action in [0, 1]^action_size. Envs are written for one instance; callers vmap them.

`EnvState` holds the MDP side of every backend: the control carry (4 Hz filter), the history, the
bank trajectory index and time, s(t), the reward and flags of the step just taken (`terminal`:
safety abort, no bootstrap; `truncated`: trajectory end, bootstrapped), the step metrics {e_q,
e_v, abs_err_q (7,), abs_err_v (7,), abort_reason, clipped} and the rng. A backend's state adds
its physics fields by subclassing (MJX: mjx.Data, the episode's physical parameters and the
last commanded segment; toy / learned: the joint state).

`BankEnv.step` is the step of every backend:

    p_r(t+1) from the bank -> mdp.apply_action (scale -> 4 Hz filter -> corrected, clipped
    reference q_f, q̇_f) -> backend physics (`step_physics`) -> mdp.post_physics (reward against
    the UNCORRECTED reference, safety abort, truncation, history push, s(t+1))

and `BankEnv.reset` the reset of every backend (a fresh bank trajectory unless `traj` is given,
the backend's start (`reset_physics`), then the MDP's episode start). Episode convention: the
episode follows one reference of length L; at step t (0 <= t <= L-2) the action corrects point
t+1; `truncated` is set when point L-1 has been reached. A backend supplies its physics only:

    reset_physics(traj, ref, *keys) -> (fields, q_obs, qd_obs)
    step_physics(state, q_f, qd_f) -> Physics(fields, rng, q_obs, qd_obs, q_true, finite)

`fields` are the backend's own state fields; `reset_keys` says how many rng keys its reset takes.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Protocol, runtime_checkable

import flax.struct
import jax
import jax.numpy as jnp

from srcp_jax import mdp
from srcp_jax.envs import common as _common


@runtime_checkable
class Env(Protocol):
    """What pretraining and evaluation need of an env (see the module docstring)."""

    obs_size: int
    mdp_cfg: mdp.MDPConfig
    num_traj: int
    bank_len: jax.Array

    @property
    def action_size(self) -> int: ...

    def reset(self, rng: jax.Array, traj: Optional[jax.Array] = None) -> "EnvState": ...

    def step(self, state: "EnvState", u: jax.Array) -> "EnvState": ...

    def step_autoreset(self, state: "EnvState", u: jax.Array) -> tuple["EnvState", "EnvState"]: ...


@flax.struct.dataclass
class EnvState:
    """The MDP side of every backend's state; a backend subclasses it with its physics fields."""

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


class Physics(NamedTuple):
    """What a backend's `step_physics` returns to the shared step."""

    fields: dict  # the backend's own state fields after the step
    rng: jax.Array  # the state's next rng
    q_obs: jax.Array  # (7,) reading the policy sees (encoder noise included)
    qd_obs: jax.Array
    q_true: jax.Array  # (7,) true link positions (path tolerance, limits)
    finite: jax.Array  # () bool: the physics state stayed finite


class BankEnv:
    """Shared part of the env backends: the on-device trajectory bank, `reset`, `step` and
    `step_autoreset` (module docstring). Subclasses set `State`, `reset_keys`, `path_tolerance`,
    `limit_margin` (None: no joint-limit abort) and `mdp_cfg`, call `_set_bank` and implement
    `reset_physics` and `step_physics`. Instances hold static things only."""

    obs_size = mdp.OBS_SIZE
    State: type = EnvState
    reset_keys: int = 2  # rng keys the backend's reset takes (after the trajectory draw)
    limit_margin: Optional[float] = None

    @property
    def action_size(self) -> int:
        """The policy's action size for this env's MDP (14, or 7 without velocity corrections)."""
        return mdp.action_dim(self.mdp_cfg)

    def _set_bank(self, bank_q, bank_qd, bank_len) -> None:
        self.bank_q, self.bank_qd, self.bank_len = _common.device_bank(bank_q, bank_qd, bank_len)
        self.num_traj = int(self.bank_q.shape[0])

    def _ref(self, traj, t):
        return _common.bank_window(self, traj, t)

    # ------------------------------------------------------------------ backend hooks
    def reset_physics(self, traj, ref, *keys) -> tuple[dict, jax.Array, jax.Array]:
        raise NotImplementedError

    def step_physics(self, state: EnvState, q_f: jax.Array, qd_f: jax.Array) -> Physics:
        raise NotImplementedError

    # ------------------------------------------------------------------ API
    def reset(self, rng: jax.Array, traj: Optional[jax.Array] = None) -> Any:
        rng, k_traj, *keys = jax.random.split(rng, 2 + self.reset_keys)
        if traj is None:
            traj = jax.random.randint(k_traj, (), 0, self.num_traj)
        traj = jnp.asarray(traj, jnp.int32)
        ref = self._ref(traj, 0)
        fields, q, qd = self.reset_physics(traj, ref, *keys)
        hist, carry, obs, metrics = _common.episode_start(self.mdp_cfg, q, qd, *ref)
        return self.State(**fields, carry=carry, hist=hist, traj=traj, t=jnp.int32(0), obs=obs,
                          reward=jnp.float32(0.0), terminal=jnp.bool_(False), truncated=jnp.bool_(False),
                          metrics=metrics, rng=rng)

    def step(self, state: EnvState, u: jax.Array) -> Any:
        cfg = self.mdp_cfg
        t = state.t
        p_r_t, p_r1, _ = self._ref(state.traj, t)
        dq = state.hist.p_o[2, :7] - p_r_t[:7]  # the reading at t minus the reference at t
        carry, q_f, qd_f, a_applied, info = mdp.apply_action(cfg, state.carry, u, p_r1[:7], p_r1[7:], dq)
        ph = self.step_physics(state, q_f, qd_f)
        hist, obs, r, terminal, truncated, metrics = mdp.post_physics(
            cfg, state.hist, t, self.bank_q[state.traj], self.bank_qd[state.traj], self.bank_len[state.traj],
            ph.q_obs, ph.qd_obs, ph.q_true, ph.finite, q_f, a_applied, info, self.path_tolerance, self.limit_margin)
        return state.replace(**ph.fields, carry=carry, hist=hist, t=t + 1, obs=obs, reward=r, terminal=terminal,
                             truncated=truncated, metrics=metrics, rng=ph.rng)

    def step_autoreset(self, state: EnvState, u: jax.Array):
        """step, then reset with a fresh trajectory where the episode ended (envs/common.py)."""
        return _common.step_autoreset(self, state, u)
