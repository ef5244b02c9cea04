"""The ILC teacher and DAgger of `srcp_jax.distill`, run in a vectorised env (the MJX simulator)
instead of on the robot: a student that has seen no real data at all.

An *episode* is a (bank trajectory, reset key) pair: the key fixes the episode's randomised
physics (masses, stiffness, latency, payload, disturbance torques: whatever the env's
randomisation draws), so every ILC execution of an episode runs the same simulated robot, with
fresh encoder noise each time (`noise_keys`). Per episode:

1. `ilc_tapes`: `distill.ilc_tape`'s update law (P-type with lead, zero-phase Q-filter, bound,
   back-tracking after an abort) on the raw action tape u (H-1, A), every execution played through
   the env's own action path (`env.step(state, u)`); all episodes of a batch at once.
2. `run_episodes` with the scored tape records the states s(t): the teacher's (s, u) pairs.
3. DAgger: `run_episodes` with the student's mode; the states it visits are labelled with the
   episode's tape at the same step, as on the robot.

`run_episodes` steps a batch of episodes in one `lax.while_loop` that stops at the batch's longest
trajectory; callers sort episodes by length (`length_batches`) so that little work is padding.
The env is any `envs.base.Env` (the toy env in tests, `MJXEnv` for the real use).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import distill
from srcp_jax import ilc
from srcp_jax import mdp
from srcp_jax.agents import sac

NJ = mdp.NUM_JOINTS


def length_batches(lengths: np.ndarray, batch: int) -> list[np.ndarray]:
    """Episode indices sorted by trajectory length, cut into batches of at most `batch`."""
    order = np.argsort(np.asarray(lengths), kind="stable")
    return [order[i:i + batch] for i in range(0, len(order), batch)]


@functools.lru_cache(maxsize=16)
def _runner(env, use_policy: bool, sac_cfg):
    """Jitted batch rollout (see `run_episodes`); cached per env, mode and SAC config (one compile
    per batch size: callers keep it fixed)."""
    H = int(env.bank_q.shape[1])
    A = env.action_size

    @jax.jit
    def run(keys, noise_keys, trajs, tape, actor_params):
        B = trajs.shape[0]
        s = jax.vmap(env.reset)(keys, trajs)
        s = s.replace(rng=noise_keys)  # same physics as every other execution, fresh noise
        n_steps = jnp.max(env.bank_len[trajs]) - 1
        out = {"q_read": jnp.zeros((B, H, NJ), jnp.float32), "alive": jnp.zeros((B, H - 1), bool),
               "err_q": jnp.zeros((B, NJ), jnp.float32), "aborted": jnp.zeros((B,), bool),
               "u": jnp.zeros((B, H - 1, A), jnp.float32), "obs": jnp.zeros((B, H - 1, s.obs.shape[-1]), jnp.float32)}

        def body(c):
            s, alive, t, out = c
            if use_policy:
                u = sac.act(actor_params, s.obs, None, deterministic=True, cfg=sac_cfg)
            else:
                u = jax.lax.dynamic_index_in_dim(tape, t, axis=1, keepdims=False)
            s2 = jax.vmap(env.step)(s, u)
            a = alive[:, None].astype(jnp.float32)
            out = dict(out)
            out["alive"] = out["alive"].at[:, t].set(alive)
            out["u"] = out["u"].at[:, t].set(u)
            out["obs"] = out["obs"].at[:, t].set(s.obs)
            q_new = s2.hist.p_o[:, 2, :NJ]  # the reading after the step: point t+1
            out["q_read"] = out["q_read"].at[:, t + 1].set(jnp.where(alive[:, None], q_new, 0.0))
            out["err_q"] = out["err_q"] + a * s2.metrics["abs_err_q"]
            out["aborted"] = out["aborted"] | (alive & s2.terminal)
            s = jax.tree.map(lambda new, old: jnp.where(alive.reshape((-1,) + (1,) * (new.ndim - 1)), new, old), s2, s)
            alive = alive & ~(s2.terminal | s2.truncated)
            return s, alive, t + 1, out

        _, _, _, out = jax.lax.while_loop(lambda c: (c[2] < n_steps) & jnp.any(c[1]), body,
                                          (s, jnp.ones((B,), bool), jnp.int32(0), out))
        n = jnp.maximum(jnp.sum(out["alive"], axis=1), 1)
        out["sum_err"] = jnp.sum(out.pop("err_q"), axis=1) / n  # Σ_j time-averaged |Δq_j| (rad)
        return out

    return run


def run_episodes(env, keys, noise_keys, trajs, *, tape=None, actor_params=None, sac_cfg=None) -> dict:
    """One execution of each episode (keys (B, 2) fix the physics, noise_keys (B, 2) the encoder
    noise, trajs (B,) bank indices), driven by `tape` (B, H-1, A) raw actions or, if
    `actor_params` is given, the policy's mode. Returns arrays: q_read (B, H, 7) the reading at
    each point (0 where not reached), alive (B, H-1) step t was sent, u (B, H-1, A) the actions
    sent, obs (B, H-1, obs) the states seen, sum_err (B,) Σ joint error (rad),
    aborted (B,)."""
    use_policy = actor_params is not None
    if use_policy == (tape is not None):
        raise ValueError("run_episodes needs exactly one of tape and actor_params")
    if use_policy and sac_cfg is None:
        raise ValueError("run_episodes with actor_params needs sac_cfg")
    fn = _runner(env, use_policy, sac_cfg if use_policy else None)
    B = int(np.shape(trajs)[0])
    if not use_policy:
        tape = jnp.asarray(tape, jnp.float32)
    return fn(jnp.asarray(keys), jnp.asarray(noise_keys), jnp.asarray(trajs, jnp.int32),
              tape if not use_policy else jnp.zeros((B, 1, 1), jnp.float32),
              actor_params if use_policy else jnp.zeros(()))


def masked_q_filter(x, n, alpha):
    """`ilc.q_filter` along axis 0 of x (T, ...) over its first n rows only (rows >= n are
    returned as the forward pass leaves them; nothing there is used)."""

    def fwd(y, xt):
        y = y + alpha * (xt - y)
        return y, y

    _, f = jax.lax.scan(fwd, x[0], x[1:])
    f = jnp.concatenate([x[:1], f], axis=0)
    ts = jnp.arange(x.shape[0])

    def bwd(y, inp):
        ft, t = inp
        y = jnp.where(t >= n - 1, ft, y + alpha * (ft - y))
        return y, y

    _, b = jax.lax.scan(bwd, f[-1], (f[::-1], ts[::-1]))
    return b[::-1]


@functools.partial(jax.jit, static_argnames=("cfg",))
def ilc_step(cfg: ilc.ILCConfig, bound, d, e_point, length, gain):
    """The next correction of one episode: d (H-1, 7) the policy's part of the q correction that
    produced e_point (H, 7) = q_ref - reading at each point (0 where not reached and at point 0),
    `length` the trajectory's points. d(t) learns from e(t + 1 + lead), clamped to the last point."""
    t = jnp.arange(d.shape[0])
    e = e_point[jnp.minimum(t + 1 + cfg.lead, length - 1)]
    x = d + gain * jnp.asarray(cfg.gain_q, jnp.float32) * e
    if cfg.q_cutoff_hz is not None:
        x = masked_q_filter(x, length - 1, ilc.q_filter_alpha(cfg.q_cutoff_hz, cfg.dt))
    return jnp.clip(x, -bound, bound)


def point_errors(env, trajs, res) -> jnp.ndarray:
    """(B, H, 7) q_ref - reading at every point reached (0 at point 0 and past the last reading)."""
    q_ref = env.bank_q[jnp.asarray(trajs)][..., :NJ]
    reached = jnp.concatenate([jnp.zeros_like(res["alive"][:, :1]), res["alive"]], axis=1)
    e = jnp.where(reached[..., None], q_ref - res["q_read"], 0.0)
    return jnp.where(jnp.isfinite(e), e, 0.0)


def ilc_tapes(env, keys, trajs, cfg: ilc.ILCConfig, *, noise_seed: int = 0):
    """ILC in the policy's raw-action space for a batch of episodes (`distill.ilc_tape`'s law,
    back-tracking included). Returns (u tapes (B, H-1, 7) of the scored execution, its
    `run_episodes` result with the states recorded, Σ errors (rad) (iterations + 1, B))."""
    mdp_cfg = env.mdp_cfg
    distill.check_mdp(mdp_cfg)
    trajs = jnp.asarray(trajs, jnp.int32)
    B, H = int(trajs.shape[0]), int(env.bank_q.shape[1])
    length = env.bank_len[trajs]
    bound = jnp.asarray(cfg.bound_scale * distill.policy_bound(mdp_cfg), jnp.float32)
    step = jax.vmap(lambda d, e, n, g: ilc_step(cfg, bound, d, e, n, g))
    d = jnp.zeros((B, H - 1, NJ), jnp.float32)
    ok_d, ok_e, has_ok = d, jnp.zeros((B, H, NJ), jnp.float32), jnp.zeros((B,), bool)
    gain = jnp.ones((B,), jnp.float32)
    sums = []
    for k in range(cfg.iterations + 1):
        nk = jax.vmap(lambda key: jax.random.fold_in(key, noise_seed * 1000 + k))(jnp.asarray(keys))
        res = run_episodes(env, keys, nk, trajs, tape=distill.tape_from_correction(mdp_cfg, d, jnp))
        sums.append(np.asarray(res["sum_err"]))
        if k == cfg.iterations:
            break
        e = point_errors(env, trajs, res)
        ab = res["aborted"]
        gain = jnp.where(ab, gain * cfg.abort_gain_factor, gain)
        take_new = ~ab | ~has_ok  # an abort backs off to the last completed execution, if any
        base_d = jnp.where(take_new[:, None, None], d, ok_d)
        base_e = jnp.where(take_new[:, None, None], e, ok_e)
        ok_d = jnp.where(~ab[:, None, None], d, ok_d)
        ok_e = jnp.where(~ab[:, None, None], e, ok_e)
        has_ok = has_ok | ~ab
        d = step(base_d, base_e, length, gain)
    return distill.tape_from_correction(mdp_cfg, d, jnp), res, np.stack(sums)


def masked_pairs(res, tape) -> tuple[np.ndarray, np.ndarray]:
    """(obs, u) rows of the steps that were sent: a rollout's states labelled with `tape`."""
    m = np.asarray(res["alive"])
    return np.asarray(res["obs"])[m], np.asarray(tape)[m]


def reservoir_slots(seen: int, m: int, capacity: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Reservoir sampling (Vitter's Algorithm R) for a block of m rows arriving after `seen` rows,
    when all `capacity` slots are taken (seen >= capacity): row j (the (seen + j)-th row overall)
    replaces the stored row in a slot drawn from [0, seen + j] if the draw is below `capacity`, so
    the stored rows stay a uniform sample of all rows seen. Returns (rows, slots), unique slots, a
    later row winning a slot drawn twice (as the sequential algorithm). The draws depend on (seed,
    seen) only, so a run that sends the same blocks repeats them."""
    if seen < capacity:
        raise ValueError(f"reservoir_slots: {seen} rows seen is below the capacity {capacity}; fill the free slots first")
    t = seen + np.arange(m, dtype=np.int64)
    s = np.random.default_rng([seed, seen]).integers(0, t + 1)
    rows = np.nonzero(s < capacity)[0]
    slots = s[rows]
    _, last = np.unique(slots[::-1], return_index=True)  # the last occurrence of each slot
    keep = np.sort(len(rows) - 1 - last)
    return rows[keep], slots[keep]
