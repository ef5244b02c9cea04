"""Real-robot transition data for the coarse simulator (paper, "Informed Initialization": a forward
model fitted to 200 trajectories executed on the real robot).

`record(robot_factory, trajs, n, correction_scale, seed)` executes the first n references of a
`TrajectorySet` on the robot through `evaluation.run_reference`. The commanded point is the
baseline reference corrected by a random, smooth action pushed through the ONE action path,
`mdp.apply_action` (scale -> 4 Hz filter -> corrected, clipped reference), so the data covers the
commands a policy will send:

    z(t+1) = ρ z(t) + sqrt(1 - ρ²) ε,  ε ~ N(0, I_14),  ρ = exp(-dt/τ)   (discretised OU, z ~ N(0, 1))
    u(t)   = 0.5 + 0.5 · s_i · tanh(z(t))                               in [0, 1]^14

with a per-trajectory amplitude s_i ~ U(0, correction_scale) and correlation time τ_i log-uniform
in `tau_range` (so the set mixes near-baseline trajectories with strongly corrected ones, and
slowly varying offsets with faster wiggles). correction_scale = 0 gives u = 0.5, i.e. zero
correction: exactly the baseline. correction_scale must be in [0, 1] (1: the whole action range).

The dataset is a `TrajectorySet` (the reference in q/qd/qdd, waypoints etc. as given) with extras
per trajectory (padding past n_reached repeats the last valid row, so every array is finite):
  q_obs, qd_obs (N, T, 7)  encoder readings, row 0 after reset
  q_cmd, qd_cmd (N, T, 7)  commanded corrected reference, row 0 = reference start
  u (N, T, 14)             raw action in [0, 1] used for point t+1 (row T-1 unused: 0.5)
  n_reached (N,)           points reached (length unless aborted); aborted (N,) bool
  amplitude, tau (N,)      the per-trajectory correction process parameters
metadata['dynamics_data'] holds the version, the correction settings, the user's seed arguments
and the robot description the caller passes (nothing read from the robot's hidden parameters).

Incremental saving: every finished trajectory is written atomically to `<out>.parts/NNNNNN.npz`;
`record(..., out=path)` resumes from those parts (same settings required) and, when done, writes
the assembled set atomically to `out` and removes the parts. An interruption loses at most the
trajectory in flight.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import evaluation as ev
from srcp_jax import mdp
from srcp_jax import provenance
from srcp_jax import trajectories as tr

VERSION = "srcp-dyn-data-1"
DEFAULT_N = 200  # the paper's 200 real-robot trajectories
EXTRA_KEYS = ("q_obs", "qd_obs", "q_cmd", "qd_cmd", "u", "n_reached", "aborted", "amplitude", "tau")


class DynamicsDataError(ValueError):
    """A dynamics data file (or its parts) is unusable; the message names the problem."""


class ActionReplay:
    """Sends precomputed raw actions u (L, 14) (`ou_actions`) through the MDP's action path:
    `corrector(t, reading, q_ref, qd_ref)` as `evaluation.run_reference` expects."""

    def __init__(self, cfg: mdp.MDPConfig, apply_fn, u: np.ndarray, q_ref0, qd_ref0):
        self.apply_fn, self.u = apply_fn, u
        self.carry = mdp.carry_init(cfg, jnp.asarray(q_ref0, jnp.float32), jnp.asarray(qd_ref0, jnp.float32))

    def __call__(self, t, reading, q_ref, qd_ref):
        del reading
        self.carry, q_f, qd_f = self.apply_fn(self.carry, jnp.asarray(self.u[t], jnp.float32),
                                              jnp.asarray(q_ref[t + 1], jnp.float32),
                                              jnp.asarray(qd_ref[t + 1], jnp.float32))
        return np.asarray(q_f, np.float64), np.asarray(qd_f, np.float64)


def _apply_fn(cfg: mdp.MDPConfig):
    @jax.jit
    def f(carry, u, q_r, qd_r):
        carry, q_f, qd_f, _, _ = mdp.apply_action(cfg, carry, u, q_r, qd_r)
        return carry, q_f, qd_f

    return f


def _pad_last(a: np.ndarray, n: int) -> np.ndarray:
    a = a.copy()
    if 0 < n < a.shape[0]:
        a[n:] = a[n - 1]
    return a


def _check_args(n: int, set_size: int, correction_scale: float, tau_range) -> None:
    if n < 1 or n > set_size:
        raise ValueError(f"n must be in [1, {set_size}] (the trajectory set's size), got {n}")
    if not 0.0 <= correction_scale <= 1.0:
        raise ValueError(f"correction_scale must be in [0, 1], got {correction_scale}")
    if not 0.0 < tau_range[0] <= tau_range[1]:
        raise ValueError(f"tau_range must be 0 < lo <= hi, got {tau_range}")


def _settings(n, correction_scale, seed, tau_range, mdp_cfg, robot_info) -> dict:
    return {"version": VERSION, "n": int(n), "correction_scale": float(correction_scale), "seed": int(seed),
            "tau_range_s": [float(tau_range[0]), float(tau_range[1])],
            "process": "u = 0.5 + 0.5 s tanh(z), z discretised OU (unit variance), s ~ U(0, correction_scale), "
                       "tau log-uniform in tau_range_s; then mdp.apply_action",
            "mdp_config_hash": mdp_cfg.config_hash(), "robot": dict(robot_info or {})}


def record_one(robot, trajs: tr.TrajectorySet, i: int, correction_scale: float, seed: int,
               tau_range=(0.1, 2.0), mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(), apply_fn=None) -> dict:
    """Run trajectory i of `trajs`; returns the per-trajectory arrays (EXTRA_KEYS) padded to T_max.
    The random process of trajectory i depends only on (seed, i)."""
    if not 0.0 <= correction_scale <= 1.0:
        raise ValueError(f"correction_scale must be in [0, 1], got {correction_scale}")
    T_max, L = trajs.t_max, int(trajs.lengths[i])
    u_plan, amp, tau = ou_actions(L, correction_scale, seed, i, tau_range, mdp_cfg.dt)
    q_ref, qd_ref = trajs.q[i, :L], trajs.qd[i, :L]
    corr = None
    if correction_scale > 0.0:
        corr = ActionReplay(mdp_cfg, apply_fn or _apply_fn(mdp_cfg), u_plan, q_ref[0], qd_ref[0])
    log = ev.run_reference(robot, q_ref, qd_ref, corr)
    n = int(log.n_reached)
    out = {}
    for k in ("q_obs", "qd_obs", "q_cmd", "qd_cmd"):
        a = np.zeros((T_max, 7))
        a[:L] = getattr(log, k)
        a[L:] = a[L - 1]
        out[k] = _pad_last(a, n)
    u = np.full((T_max, mdp.ACTION_SIZE), 0.5)
    if corr is not None:
        u[: n - 1] = u_plan[: n - 1]  # the actions sent; rows after the last sent command stay 0.5
    out["u"] = u
    out.update(n_reached=np.int64(n), aborted=np.bool_(log.aborted), amplitude=np.float64(amp), tau=np.float64(tau))
    return out


def _write_part(path: Path, arrays: dict, settings_json: str):
    provenance.write_npz(path, settings_json=np.array(settings_json), **arrays)


def _read_part(path: Path, settings_json: str) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:
        raise DynamicsDataError(f"{path}: unreadable part file ({type(e).__name__}: {e}); delete it to re-record") from e
    if str(d.pop("settings_json", "")) != settings_json:
        raise DynamicsDataError(f"{path}: recorded with different settings than this call; use another --out "
                                f"or delete {path.parent}")
    missing = [k for k in EXTRA_KEYS if k not in d]
    if missing:
        raise DynamicsDataError(f"{path}: missing arrays {missing}")
    return d


def record(robot_factory: Callable[[], object], trajs: tr.TrajectorySet, n: int = DEFAULT_N,
           correction_scale: float = 1.0, seed: int = 0, *, out=None, tau_range=(0.1, 2.0),
           mdp_cfg: mdp.MDPConfig = mdp.MDPConfig(), robot_info: Optional[dict] = None,
           progress: Optional[Callable[[int, int], None]] = None) -> tr.TrajectorySet:
    """Record n trajectories (module docstring). robot_factory() builds the robot once; robot_info
    (e.g. {'hidden_seed': 0, 'payload_kg': 0.0}: the arguments the user gave) goes to the metadata.
    With `out`, finished trajectories are saved as parts and the assembled set is saved to `out`."""
    _check_args(n, len(trajs), correction_scale, tau_range)
    settings = _settings(n, correction_scale, seed, tau_range, mdp_cfg, robot_info)
    settings_json = json.dumps(settings, sort_keys=True)
    parts_dir = None
    if out is not None:
        out = Path(out)
        if out.suffix != ".npz":
            out = out.with_suffix(".npz")
        parts_dir = out.with_name(out.name + ".parts")
        parts_dir.mkdir(parents=True, exist_ok=True)
    robot = robot_factory()
    apply_fn = _apply_fn(mdp_cfg)
    rows = []
    for i in range(n):
        part = parts_dir / f"{i:06d}.npz" if parts_dir is not None else None
        if part is not None and part.is_file():
            rows.append(_read_part(part, settings_json))
        else:
            row = record_one(robot, trajs, i, correction_scale, seed, tau_range, mdp_cfg, apply_fn)
            if part is not None:
                _write_part(part, row, settings_json)
            rows.append(row)
        if progress:
            progress(i + 1, n)
    ds = trajs.subset(np.arange(n))
    T = ds.t_max
    ds.extras = dict(ds.extras)
    for k in EXTRA_KEYS:
        ds.extras[k] = np.stack([np.asarray(r[k])[:T] if np.ndim(r[k]) else r[k] for r in rows])
    ds.metadata["dynamics_data"] = dict(settings, n_aborted=int(ds.extras["aborted"].sum()),
                                        source_trajectories=trajs.metadata.get("standard_set", {}))
    if out is not None:
        ds.save(out)
        shutil.rmtree(parts_dir, ignore_errors=True)
    return ds


def load(path) -> tr.TrajectorySet:
    """Load a dataset written by `record`; DynamicsDataError names what is wrong."""
    ds = tr.load(path)
    meta = ds.metadata.get("dynamics_data")
    if not meta:
        raise DynamicsDataError(f"{path}: a trajectory set without dynamics data (no metadata['dynamics_data'])")
    if meta.get("version") != VERSION:
        raise DynamicsDataError(f"{path}: dynamics data version {meta.get('version')!r}, this code reads {VERSION!r}")
    missing = [k for k in EXTRA_KEYS if k not in ds.extras]
    if missing:
        raise DynamicsDataError(f"{path}: missing extras {missing}")
    return ds


def transitions(ds: tr.TrajectorySet, indices=None) -> tuple[np.ndarray, np.ndarray]:
    """One-step pairs from trajectories `indices` (default all): X (M, 28) = [q_o(t), q̇_o(t),
    q_f(t+1), q̇_f(t+1)], Y (M, 14) = [q_o(t+1), q̇_o(t+1)], t = 0 .. n_reached - 2."""
    idx = np.arange(len(ds)) if indices is None else np.asarray(indices)
    X, Y = [], []
    e = ds.extras
    for i in idx:
        n = int(e["n_reached"][i])
        if n < 2:
            continue
        p_o = np.concatenate([e["q_obs"][i, :n], e["qd_obs"][i, :n]], -1)
        p_f = np.concatenate([e["q_cmd"][i, 1:n], e["qd_cmd"][i, 1:n]], -1)
        X.append(np.concatenate([p_o[:-1], p_f], -1))
        Y.append(p_o[1:])
    return np.concatenate(X).astype(np.float32), np.concatenate(Y).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# The same recorder on a vectorised JAX env (the MJX env, at scale on a GPU)
# ------------------------------------------------------------------------------------------------


def ou_actions(L: int, correction_scale: float, seed: int, i: int, tau_range=(0.1, 2.0),
               dt: float = mdp.MDPConfig().dt) -> tuple[np.ndarray, float, float]:
    """(u (L, 14), amplitude, tau): the raw actions of trajectory i of length L (rows 0 .. L-2 used;
    row L-1 = 0.5), a function of (seed, i) only; `record_one` (robot) and `record_env` (vectorised
    env) both send these, so they apply identical corrections to the same trajectory."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(i), 0xD7A]))
    amp = rng.uniform(0.0, correction_scale)
    lo, hi = np.log(tau_range[0]), np.log(tau_range[1])
    tau = float(np.exp(rng.uniform(lo, hi)))
    u = np.full((L, mdp.ACTION_SIZE), 0.5)
    if correction_scale > 0.0:
        rho = math.exp(-dt / tau)
        z = rng.standard_normal(mdp.ACTION_SIZE)
        for t in range(L - 1):
            u[t] = 0.5 + 0.5 * amp * np.tanh(z)
            z = rho * z + math.sqrt(1.0 - rho ** 2) * rng.standard_normal(mdp.ACTION_SIZE)
    return u, float(amp if correction_scale > 0.0 else 0.0), tau


def record_env(env, trajs: tr.TrajectorySet, n: Optional[int] = None, correction_scale: float = 1.0,
               seed: int = 0, *, batch_size: int = 1024, tau_range=(0.1, 2.0), env_seed: int = 0,
               robot_info: Optional[dict] = None, out=None,
               progress: Optional[Callable[[int, int], None]] = None) -> tr.TrajectorySet:
    """`record` on a vectorised JAX env (e.g. `MJXEnv`) whose trajectory bank is `trajs` (bank index
    i = trajectory i): batches of `batch_size` trajectories, reset to their index and stepped with
    the raw actions of `ou_actions` through `env.step` (the env applies `mdp.apply_action` itself),
    inside one jitted `lax.scan` per batch. Same dataset format and metadata as `record` (plus
    'env_seed'); the readings are the env's encoder readings (its own noise / randomisation as
    configured). Steps after an episode's end are computed but replaced by padding, as in `record`."""
    n = len(trajs) if n is None else int(n)
    _check_args(n, len(trajs), correction_scale, tau_range)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    bank_len = np.asarray(env.bank_len)
    if bank_len.shape[0] < n or not np.array_equal(bank_len[:n], np.asarray(trajs.lengths[:n])):
        raise ValueError("the env's trajectory bank must be the set's trajectories (same lengths, same order)")
    mdp_cfg = env.mdp_cfg
    T = trajs.t_max

    @jax.jit
    def run(keys, idx, u):  # u: (B, T, 14)
        s0 = jax.vmap(env.reset)(keys, idx)

        def body(s, u_t):
            s = jax.vmap(env.step)(s, u_t)
            return s, (s.hist.p_o[:, 2], s.seg[2], s.seg[3], s.terminal, s.truncated)

        _, ys = jax.lax.scan(body, s0, jnp.swapaxes(u, 0, 1)[: T - 1])
        return s0.hist.p_o[:, 2], ys

    rows = {k: [] for k in EXTRA_KEYS}
    key = jax.random.PRNGKey(env_seed)
    for b0 in range(0, n, batch_size):
        idx = np.arange(b0, min(b0 + batch_size, n))
        pad = batch_size - len(idx) if n > batch_size else 0  # one compiled shape for every batch
        idx_run = np.concatenate([idx, np.full(pad, idx[-1])])
        U, amps, taus = np.full((len(idx_run), T, mdp.ACTION_SIZE), 0.5), [], []
        for j, i in enumerate(idx):
            L = int(trajs.lengths[i])
            u, a, tau = ou_actions(L, correction_scale, seed, i, tau_range, mdp_cfg.dt)
            U[j, :L] = u
            amps.append(a)
            taus.append(tau)
        keys = jax.vmap(lambda k: jax.random.fold_in(key, k))(jnp.asarray(idx_run, jnp.uint32))
        p0, (p_o, q_f, qd_f, term, trunc) = jax.device_get(run(keys, jnp.asarray(idx_run, jnp.int32),
                                                               jnp.asarray(U, jnp.float32)))
        for j, i in enumerate(idx):
            L = int(trajs.lengths[i])
            done = np.asarray(term[:, j]) | np.asarray(trunc[:, j])
            k = int(np.argmax(done[: L - 1])) if done[: L - 1].any() else L - 2
            n_reached, aborted = k + 2, bool(term[k, j])
            obs = np.concatenate([p0[j][None], p_o[:, j]], 0)  # (T, 14): row 0 after reset
            cmd_q = np.concatenate([trajs.q[i, :1], q_f[:, j]], 0)
            cmd_qd = np.concatenate([trajs.qd[i, :1], qd_f[:, j]], 0)
            for name, a in (("q_obs", obs[:, :7]), ("qd_obs", obs[:, 7:]), ("q_cmd", cmd_q), ("qd_cmd", cmd_qd)):
                a = np.asarray(a, np.float64).copy()
                a[L:] = a[L - 1]
                rows[name].append(_pad_last(a, n_reached))
            u = U[j].copy()
            u[n_reached - 1:] = 0.5  # as record_one: rows after the last sent command are unused
            rows["u"].append(u)
            rows["n_reached"].append(n_reached)
            rows["aborted"].append(aborted)
            rows["amplitude"].append(amps[j])
            rows["tau"].append(taus[j])
        if progress:
            progress(int(idx[-1]) + 1, n)
    ds = trajs.subset(np.arange(n))
    ds.extras = dict(ds.extras)
    for k in EXTRA_KEYS:
        ds.extras[k] = np.stack(rows[k])
    settings = _settings(n, correction_scale, seed, tau_range, mdp_cfg, dict(robot_info or {}, env_seed=env_seed))
    ds.metadata["dynamics_data"] = dict(settings, n_aborted=int(ds.extras["aborted"].sum()),
                                        source_trajectories=trajs.metadata.get("standard_set", {}))
    if out is not None:
        out = Path(out)
        ds.save(out if out.suffix == ".npz" else out.with_suffix(".npz"))
    return ds


def compare(a: tr.TrajectorySet, b: tr.TrajectorySet) -> dict:
    """Gap between two recorded datasets of the same references and random corrections (e.g. the
    real robot and a simulator): per-joint RMS of q, q̇ and of the one-step change of q over the
    points both reached (experiments/compare_dynamics_data.py). ValueError if the datasets do not
    follow the same references and corrections."""
    ea, eb = a.extras, b.extras
    n = min(len(a), len(b))
    if n == 0:
        raise ValueError("no common trajectories")
    if not np.array_equal(np.asarray(a.lengths[:n]), np.asarray(b.lengths[:n])):
        raise ValueError("the datasets' first trajectories differ (different reference sets?)")
    # u past a trajectory's abort is padding (0.5): compare the actions both datasets applied, i.e.
    # u[:m - 1] for m = the points both reached (action t corrects point t + 1)
    reached = np.minimum(np.asarray(ea["n_reached"][:n]), np.asarray(eb["n_reached"][:n]))
    if not all(np.allclose(ea["u"][i, :max(int(m) - 1, 0)], eb["u"][i, :max(int(m) - 1, 0)])
               for i, m in enumerate(reached)):
        raise ValueError("the datasets' random corrections differ (different --seed / --correction-scale?)")
    dq, dqd, ddq = [], [], []
    for i, m in enumerate(int(x) for x in reached):
        if m < 2:
            continue
        dq.append(ea["q_obs"][i, :m] - eb["q_obs"][i, :m])
        dqd.append(ea["qd_obs"][i, :m] - eb["qd_obs"][i, :m])
        ddq.append(np.diff(ea["q_obs"][i, :m], axis=0) - np.diff(eb["q_obs"][i, :m], axis=0))
    rms = lambda x: np.sqrt(np.mean(np.concatenate(x) ** 2, axis=0))  # noqa: E731
    return {"n_trajectories": n, "points": int(sum(len(x) for x in dq)),
            "q_rms_1e-3rad": (1e3 * rms(dq)).tolist(), "qd_rms_rad_s": rms(dqd).tolist(),
            "one_step_dq_rms_1e-3rad": (1e3 * rms(ddq)).tolist(),
            "aborted": {"a": int(np.sum(ea["aborted"][:n])), "b": int(np.sum(eb["aborted"][:n]))}}
