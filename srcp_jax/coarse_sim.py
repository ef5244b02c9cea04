"""Neural coarse simulator (paper, "Informed Initialization"): a forward model of the real robot
under the vendor controller at the 20 Hz policy rate.

    input  x = [q_o(t), q̇_o(t), q_f(t+1), q̇_f(t+1)]  (28; q_f, q̇_f the COMMANDED corrected point)
    output y = [q_o(t+1), q̇_o(t+1)]                    (14)

Network: the paper's 28 -> 64 -> 32 -> 14 MLP (`CoarseSimConfig.hidden = (64, 32)`), tanh hidden
activations (the paper names no activation; tanh is smooth, which a model that is rolled forward
for 100+ steps benefits from; 'relu' is selectable). Inputs are standardised with the training
set's per-feature mean / SD. With `predict_delta=True` (default) the network predicts the change
Δ = y - p_o(t), standardised with the training set's Δ mean / SD, and y = p_o(t) + Δ; with False it
predicts y standardised directly. The loss is the MSE in the standardised output space.

Training (`fit`): Adam (paper: lr 1e-4) on minibatches, one epoch = one `lax.scan` over the
shuffled minibatches, `eval_every` epochs per jitted call (a scan over epochs), validation loss
after every epoch; "until convergence" = early stopping with `patience` epochs without a
validation improvement of more than `min_delta` (relative); the best-validation parameters are
kept. The validation split is by trajectory (`split_by_trajectory`).

Metrics (`one_step_rmse`, `open_loop_rmse`): per-joint RMSE of q and q̇ for one-step predictions,
and for open-loop rollouts over whole held-out trajectories (start from the recorded p_o(0),
feed the model its own predictions and the recorded commanded points, compare with the recorded
readings at t = 1 .. n_reached - 1).

Checkpoint: a directory with `config.json` (config, normalisation statistics, metadata) and
`params.npz` (flattened parameters); `load` raises CoarseSimFileError naming the problem.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable, Optional

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from srcp_jax import dynamics_data as dd
from srcp_jax.configs import Config

IN_SIZE, OUT_SIZE = 28, 14
FORMAT_VERSION = "srcp_jax.coarse_sim/1"


class CoarseSimFileError(ValueError):
    """A coarse-simulator checkpoint is missing, corrupt or incompatible."""


@dataclasses.dataclass(frozen=True)
class CoarseSimConfig(Config):
    hidden: tuple = (64, 32)
    activation: str = "tanh"
    predict_delta: bool = True
    learning_rate: float = 1e-4  # paper
    batch_size: int = 256
    max_epochs: int = 3000
    patience: int = 100  # epochs without validation improvement
    min_delta: float = 1e-4  # relative improvement that counts
    eval_every: int = 25  # epochs per jitted call
    val_fraction: float = 0.15
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if self.activation not in ("tanh", "relu"):
            raise ValueError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be positive layer widths, got {self.hidden}")
        for name in ("batch_size", "max_epochs", "patience", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.learning_rate > 0 and 0.0 < self.val_fraction < 1.0):
            raise ValueError("learning_rate must be > 0 and val_fraction in (0, 1)")


class MLP(nn.Module):
    hidden: tuple
    activation: str

    @nn.compact
    def __call__(self, x):
        act = jnp.tanh if self.activation == "tanh" else nn.relu
        for h in self.hidden:
            x = act(nn.Dense(h)(x))
        return nn.Dense(OUT_SIZE)(x)


@flax.struct.dataclass
class Normalizer:
    x_mean: jnp.ndarray  # (28,)
    x_std: jnp.ndarray
    y_mean: jnp.ndarray  # (14,) of Δ (predict_delta) or of y
    y_std: jnp.ndarray


@flax.struct.dataclass
class CoarseSim:
    """A fitted model: parameters, normalisation, static config. `predict(p_o, p_f)` -> p_o(t+1)."""

    params: Any
    norm: Normalizer
    config: CoarseSimConfig = flax.struct.field(pytree_node=False)

    def net(self) -> MLP:
        return MLP(self.config.hidden, self.config.activation)

    def predict(self, p_o: jnp.ndarray, p_f: jnp.ndarray) -> jnp.ndarray:
        """p_o (..., 14) = [q_o(t), q̇_o(t)], p_f (..., 14) = [q_f(t+1), q̇_f(t+1)] -> (..., 14)."""
        return _predict(self.net(), self.params, self.norm, self.config.predict_delta, p_o, p_f)


def _predict(net, params, norm, delta, p_o, p_f):
    x = jnp.concatenate([p_o, p_f], -1)
    z = net.apply(params, (x - norm.x_mean) / norm.x_std)
    y = z * norm.y_std + norm.y_mean
    return p_o + y if delta else y


def make_normalizer(X: np.ndarray, Y: np.ndarray, predict_delta: bool) -> Normalizer:
    T = Y - X[:, :OUT_SIZE] if predict_delta else Y
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Normalizer(f(X.mean(0)), f(np.maximum(X.std(0), 1e-6)), f(T.mean(0)), f(np.maximum(T.std(0), 1e-6)))


def split_by_trajectory(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train_indices, val_indices): a seeded random split of trajectory indices, >= 1 in each."""
    if n < 2:
        raise ValueError(f"need >= 2 trajectories for a train/validation split, got {n}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = min(n - 1, max(1, int(round(val_fraction * n))))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _loss(net, params, norm, delta, X, Y, w=None):
    pred_z = net.apply(params, (X - norm.x_mean) / norm.x_std)
    T = Y - X[:, :OUT_SIZE] if delta else Y
    err = (pred_z - (T - norm.y_mean) / norm.y_std) ** 2
    per = err.mean(-1)
    if w is None:
        return per.mean()
    return jnp.sum(per * w) / jnp.maximum(jnp.sum(w), 1.0)


def fit(X_train: np.ndarray, Y_train: np.ndarray, X_val: np.ndarray, Y_val: np.ndarray,
        config: CoarseSimConfig = CoarseSimConfig(),
        progress_fn: Optional[Callable[[int, dict], None]] = None) -> tuple[CoarseSim, dict]:
    """Train on (X_train, Y_train), early-stop on (X_val, Y_val). Returns (model, history) with
    history = {'epoch': [...], 'train_loss': [...], 'val_loss': [...], 'best_epoch', 'best_val_loss',
    'initial_val_loss', 'stopped'} (losses: standardised MSE)."""
    cfg = config
    X_train, Y_train = np.asarray(X_train, np.float32), np.asarray(Y_train, np.float32)
    X_val, Y_val = jnp.asarray(X_val, jnp.float32), jnp.asarray(Y_val, jnp.float32)
    if X_train.shape[1:] != (IN_SIZE,) or Y_train.shape[1:] != (OUT_SIZE,) or len(X_train) != len(Y_train):
        raise ValueError(f"fit expects X (M, {IN_SIZE}) and Y (M, {OUT_SIZE}), got {X_train.shape}, {Y_train.shape}")
    norm = make_normalizer(X_train, Y_train, cfg.predict_delta)
    net = MLP(cfg.hidden, cfg.activation)
    key = jax.random.PRNGKey(cfg.seed)
    key, k_init = jax.random.split(key)
    params = net.init(k_init, jnp.zeros((1, IN_SIZE)))
    opt = optax.adam(cfg.learning_rate)
    opt_state = opt.init(params)
    M = X_train.shape[0]
    B = min(cfg.batch_size, M)
    nb = -(-M // B)  # last batch padded with weight 0
    pad = nb * B - M
    Xt = jnp.asarray(np.concatenate([X_train, np.zeros((pad, IN_SIZE), np.float32)]))
    Yt = jnp.asarray(np.concatenate([Y_train, np.zeros((pad, OUT_SIZE), np.float32)]))
    Wt = jnp.asarray(np.concatenate([np.ones(M, np.float32), np.zeros(pad, np.float32)]))
    delta = cfg.predict_delta
    loss_fn = lambda p, x, y, w: _loss(net, p, norm, delta, x, y, w)  # noqa: E731
    val_fn = lambda p: _loss(net, p, norm, delta, X_val, Y_val)  # noqa: E731

    def epoch(carry, _):
        params, opt_state, key = carry
        key, k = jax.random.split(key)
        perm = jax.random.permutation(k, nb * B).reshape(nb, B)

        def sgd(c, idx):
            p, s = c
            l, g = jax.value_and_grad(loss_fn)(p, Xt[idx], Yt[idx], Wt[idx])
            upd, s = opt.update(g, s, p)
            return (optax.apply_updates(p, upd), s), l * jnp.sum(Wt[idx])

        (params, opt_state), ls = jax.lax.scan(sgd, (params, opt_state), perm)
        return (params, opt_state, key), (jnp.sum(ls) / M, val_fn(params), params)

    @jax.jit
    def chunk(params, opt_state, key, best_params, best_val):
        (params, opt_state, key), (tl, vl, ps) = jax.lax.scan(epoch, (params, opt_state, key), None,
                                                              length=cfg.eval_every)
        i = jnp.argmin(vl)
        better = vl[i] < best_val
        cand = jax.tree.map(lambda a: a[i], ps)
        best_params = jax.tree.map(lambda a, b: jnp.where(better, a, b), cand, best_params)
        return params, opt_state, key, best_params, tl, vl

    v0 = float(val_fn(params))
    hist = {"epoch": [], "train_loss": [], "val_loss": [], "initial_val_loss": v0}
    best_params, best_val, best_epoch = params, v0, 0
    epoch_i, stopped = 0, "max_epochs"
    while epoch_i < cfg.max_epochs:
        params, opt_state, key, best_params, tl, vl = chunk(params, opt_state, key, best_params, jnp.float32(best_val))
        tl, vl = np.asarray(tl), np.asarray(vl)
        for k in range(len(vl)):
            e = epoch_i + k + 1
            hist["epoch"].append(e)
            hist["train_loss"].append(float(tl[k]))
            hist["val_loss"].append(float(vl[k]))
        i = int(np.argmin(vl))
        if vl[i] < best_val:
            # any improvement moves the kept params (chunk did so); only a relative one resets patience
            if vl[i] < best_val * (1.0 - cfg.min_delta):
                best_epoch = epoch_i + i + 1
            best_val = float(vl[i])
        epoch_i += len(vl)
        if progress_fn:
            progress_fn(epoch_i, {"train_loss": float(tl[-1]), "val_loss": float(vl[-1]), "best_val_loss": best_val})
        if not np.all(np.isfinite(vl)):
            stopped = "non-finite loss"
            break
        if epoch_i - best_epoch >= cfg.patience:
            stopped = "converged (patience)"
            break
    hist.update(best_epoch=best_epoch, best_val_loss=best_val, stopped=stopped, epochs=epoch_i)
    return CoarseSim(best_params, norm, cfg), hist


def fit_dataset(ds, config: CoarseSimConfig = CoarseSimConfig(), progress_fn=None):
    """Split `ds` (a `dynamics_data` set) by trajectory, fit, return (model, history, (train_idx, val_idx))."""
    tr_idx, va_idx = split_by_trajectory(len(ds), config.val_fraction, config.seed)
    Xt, Yt = dd.transitions(ds, tr_idx)
    Xv, Yv = dd.transitions(ds, va_idx)
    model, hist = fit(Xt, Yt, Xv, Yv, config, progress_fn)
    return model, hist, (tr_idx, va_idx)


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------


def _per_joint(sq_sum: np.ndarray, count: float) -> dict:
    r = np.sqrt(sq_sum / max(count, 1.0))
    return {"q_rad": r[:7].tolist(), "qd_rad_s": r[7:].tolist(), "q_mean_rad": float(r[:7].mean()),
            "qd_mean_rad_s": float(r[7:].mean())}


def one_step_rmse(model: CoarseSim, X: np.ndarray, Y: np.ndarray) -> dict:
    """Per-joint RMSE of one-step predictions (and of the 'no change' predictor y = p_o(t))."""
    X, Y = jnp.asarray(X, jnp.float32), jnp.asarray(Y, jnp.float32)
    pred = jax.jit(model.predict)(X[:, :OUT_SIZE], X[:, OUT_SIZE:])
    err = np.asarray(pred - Y, np.float64)
    hold = np.asarray(X[:, :OUT_SIZE] - Y, np.float64)
    out = _per_joint((err ** 2).sum(0), len(err))
    out["hold_baseline"] = _per_joint((hold ** 2).sum(0), len(hold))
    out["n_transitions"] = int(len(err))
    return out


def rollout(model: CoarseSim, p_o0: jnp.ndarray, p_f: jnp.ndarray) -> jnp.ndarray:
    """Open loop: p_o0 (14,), p_f (T-1, 14) commanded points 1..T-1 -> predictions (T-1, 14) of p_o(1..T-1)."""
    def body(p, pf):
        n = model.predict(p, pf)
        return n, n

    return jax.lax.scan(body, p_o0, p_f)[1]


def open_loop_rmse(model: CoarseSim, ds, indices=None) -> dict:
    """Per-joint RMSE of open-loop rollouts over whole trajectories `indices` of a dynamics set
    (all readings t = 1 .. n_reached - 1), plus the per-trajectory mean over time of |q error|."""
    idx = np.arange(len(ds)) if indices is None else np.asarray(indices)
    e = ds.extras
    p_o = np.concatenate([e["q_obs"], e["qd_obs"]], -1)[idx].astype(np.float32)
    p_f = np.concatenate([e["q_cmd"], e["qd_cmd"]], -1)[idx].astype(np.float32)
    n = e["n_reached"][idx].astype(int)
    pred = jax.jit(jax.vmap(lambda a, b: rollout(model, a, b)))(jnp.asarray(p_o[:, 0]), jnp.asarray(p_f[:, 1:]))
    err = np.asarray(pred, np.float64) - p_o[:, 1:]
    mask = (np.arange(err.shape[1])[None, :] < (n[:, None] - 1)).astype(np.float64)
    sq = (err ** 2 * mask[..., None]).sum((0, 1))
    out = _per_joint(sq, mask.sum())
    per_traj_final = np.array([np.abs(err[k, n[k] - 2, :7]).max() if n[k] >= 2 else np.nan for k in range(len(idx))])
    out["max_abs_q_error_at_end_rad_mean"] = float(np.nanmean(per_traj_final))
    out["n_trajectories"], out["n_points"] = int(len(idx)), int(mask.sum())
    out["finite"] = bool(np.all(np.isfinite(pred)))
    return out


# ----------------------------------------------------------------------------------------------
# Checkpoint
# ----------------------------------------------------------------------------------------------


def save(model: CoarseSim, path, metadata: Optional[dict] = None) -> Path:
    """Write directory `path` with config.json and params.npz (each atomically)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    flat = {"/".join(str(getattr(k, "key", k)) for k in kp): np.asarray(v)
            for kp, v in jax.tree_util.tree_flatten_with_path(model.params)[0]}
    for f in dataclasses.fields(Normalizer):
        flat[f"norm/{f.name}"] = np.asarray(getattr(model.norm, f.name))
    tmp = path / "params.tmp.npz"
    np.savez(tmp, **flat)
    os.replace(tmp, path / "params.npz")
    doc = {"format_version": FORMAT_VERSION, "config": model.config.to_dict(), "in_size": IN_SIZE,
           "out_size": OUT_SIZE, "input": "[q_o(t), qd_o(t), q_f(t+1), qd_f(t+1)]",
           "output": "[q_o(t+1), qd_o(t+1)]", "metadata": metadata or {}}
    tmpj = path / "config.json.tmp"
    tmpj.write_text(json.dumps(doc, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmpj, path / "config.json")
    return path


def load(path) -> CoarseSim:
    path = Path(path)
    cj, pz = path / "config.json", path / "params.npz"
    for f in (cj, pz):
        if not f.is_file():
            raise CoarseSimFileError(f"coarse simulator checkpoint {path}: missing {f.name}")
    try:
        doc = json.loads(cj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CoarseSimFileError(f"{cj}: not valid JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format_version") != FORMAT_VERSION:
        got = doc.get("format_version") if isinstance(doc, dict) else None
        raise CoarseSimFileError(f"{cj}: format version {got!r}, this code reads {FORMAT_VERSION!r}")
    try:
        cfg = CoarseSimConfig.from_dict(doc["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CoarseSimFileError(f"{cj}: bad config ({e})") from e
    try:
        with np.load(pz, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:
        raise CoarseSimFileError(f"{pz}: not a readable .npz (corrupt or truncated): {type(e).__name__}: {e}") from e
    template = MLP(cfg.hidden, cfg.activation).init(jax.random.PRNGKey(0), jnp.zeros((1, IN_SIZE)))
    leaves_kp, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for kp, v in leaves_kp:
        name = "/".join(str(getattr(k, "key", k)) for k in kp)
        if name not in flat:
            raise CoarseSimFileError(f"{pz}: missing parameter {name!r}")
        if flat[name].shape != v.shape:
            raise CoarseSimFileError(f"{pz}: parameter {name!r} has shape {flat[name].shape}, expected {v.shape}")
        if not np.all(np.isfinite(flat[name])):
            raise CoarseSimFileError(f"{pz}: non-finite values in parameter {name!r}")
        leaves.append(jnp.asarray(flat[name], jnp.float32))
    norm = {}
    for f, size in (("x_mean", IN_SIZE), ("x_std", IN_SIZE), ("y_mean", OUT_SIZE), ("y_std", OUT_SIZE)):
        a = flat.get(f"norm/{f}")
        if a is None or a.shape != (size,) or not np.all(np.isfinite(a)):
            raise CoarseSimFileError(f"{pz}: normalisation array {f!r} missing, mis-shaped or non-finite")
        norm[f] = jnp.asarray(a, jnp.float32)
    if np.any(np.asarray(norm["x_std"]) <= 0) or np.any(np.asarray(norm["y_std"]) <= 0):
        raise CoarseSimFileError(f"{pz}: normalisation SDs must be > 0")
    return CoarseSim(jax.tree_util.tree_unflatten(treedef, leaves), Normalizer(**norm), cfg)


def metadata_of(path) -> dict:
    return json.loads((Path(path) / "config.json").read_text()).get("metadata", {})
