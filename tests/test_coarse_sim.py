"""Dynamics data recording, the neural coarse simulator and the learned-dynamics env (CPU, small).

Hand-sized data: 3 short min-jerk references (conftest) on the real robot; a synthetic linear
system for the fitting tests; a tiny pretraining run on the learned env."""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from srcp_jax import coarse_sim as cs
from srcp_jax import dynamics_data as dd
from srcp_jax import mdp
from srcp_jax import real_robot as rr
from srcp_jax import trajectories as tr
from srcp_jax.envs.learned_env import ABORT_PATH, LearnedEnv

from conftest import neutral_move


def _set_from_moves(moves) -> tr.TrajectorySet:
    """A TrajectorySet from (q, qd) joint-space moves (two waypoints: start and goal)."""
    n, T = len(moves), max(m[0].shape[0] for m in moves)
    q, qd, qdd = np.zeros((n, T, 7)), np.zeros((n, T, 7)), np.zeros((n, T, 7))
    lengths = np.array([m[0].shape[0] for m in moves])
    for i, (a, v) in enumerate(moves):
        L = a.shape[0]
        q[i, :L], qd[i, :L], q[i, L:] = a, v, a[-1]
        qdd[i, 1:L] = np.diff(v, axis=0) / 0.05
    wq = np.stack([np.stack([m[0][0], m[0][-1]]) for m in moves])
    return tr.TrajectorySet(q, qd, qdd, lengths, np.arange(T)[None] < lengths[:, None], np.full(n, 2), wq,
                            np.stack([[0, L - 1] for L in lengths]), np.zeros((n, 2, 3)), np.tile(np.eye(3), (n, 2, 1, 1)),
                            metadata={"config": {"dt": 0.05}}, extras={})


@pytest.fixture(scope="module")
def refs():
    return _set_from_moves([neutral_move(0.1, 0.6), neutral_move(-0.1, 0.8), neutral_move(0.15, 0.7)])


def test_record_round_trip_and_resume(refs, tmp_path):
    out = tmp_path / "dyn.npz"
    robot = lambda: rr.RealRobot(hidden_seed=0)  # noqa: E731
    ds = dd.record(robot, refs, 3, correction_scale=1.0, seed=1, out=out, robot_info={"hidden_seed": 0})
    assert out.is_file() and not (tmp_path / "dyn.npz.parts").exists()
    back = dd.load(out)
    for k in dd.EXTRA_KEYS:
        np.testing.assert_array_equal(back.extras[k], ds.extras[k])
    np.testing.assert_array_equal(back.q, refs.q)
    e = back.extras
    assert e["q_obs"].shape == (3, refs.t_max, 7) and e["u"].shape == (3, refs.t_max, 14)
    np.testing.assert_array_equal(e["n_reached"], refs.lengths)
    assert np.all((e["u"] >= 0) & (e["u"] <= 1)) and np.all(np.isfinite(e["q_obs"]))
    meta = back.metadata["dynamics_data"]
    assert meta["correction_scale"] == 1.0 and meta["seed"] == 1 and meta["version"] == dd.VERSION
    # the commands differ from the reference by at most a_max (the corrections are bounded) ...
    am = np.asarray(mdp.a_max(mdp.MDPConfig()))
    for i in range(3):
        L = int(refs.lengths[i])
        dq = np.abs(e["q_cmd"][i, :L] - refs.q[i, :L])
        assert np.all(dq <= am[:7] + 1e-5) and np.any(dq > 1e-4)
    X, Y = dd.transitions(back)
    assert X.shape == (int((refs.lengths - 1).sum()), 28) and Y.shape == (X.shape[0], 14)
    np.testing.assert_allclose(X[1, :14], Y[0])  # x(t+1) starts from y(t)
    # resume: parts are reused (a part with other settings is refused)
    parts = tmp_path / "p.npz.parts"
    dd.record(robot, refs, 2, 0.5, 1, out=tmp_path / "p.npz")
    parts.mkdir()
    dd._write_part(parts / "000000.npz", {k: ds.extras[k][0] for k in dd.EXTRA_KEYS}, "other settings")
    with pytest.raises(dd.DynamicsDataError, match="different settings"):
        dd.record(robot, refs, 2, 0.5, 1, out=tmp_path / "p.npz")
    # correction_scale = 0 is the baseline: commanded = reference
    base = dd.record(robot, refs, 1, 0.0, 0)
    L = int(refs.lengths[0])
    np.testing.assert_array_equal(base.extras["q_cmd"][0, :L], refs.q[0, :L])


def _synthetic(n_traj=12, T=40, seed=0):
    """p_o(t+1) = p_o(t) + 0.5 (p_f - p_o(t)) per element: a lag system on random commands."""
    rng = np.random.default_rng(seed)
    X, Y = [], []
    for _ in range(n_traj):
        p = rng.normal(0, 0.3, 14)
        f = np.cumsum(rng.normal(0, 0.05, (T, 14)), 0) + p
        for t in range(T):
            nxt = p + 0.5 * (f[t] - p)
            X.append(np.concatenate([p, f[t]]))
            Y.append(nxt)
            p = nxt
    return np.asarray(X, np.float32), np.asarray(Y, np.float32)


@pytest.fixture(scope="module")
def fitted():
    X, Y = _synthetic()
    Xv, Yv = _synthetic(3, seed=1)
    cfg = cs.CoarseSimConfig(learning_rate=3e-3, max_epochs=150, patience=50, eval_every=25, batch_size=64)
    return cs.fit(X, Y, Xv, Yv, cfg), (Xv, Yv)


@pytest.mark.slow
def test_fit_reduces_validation_loss(fitted):
    (model, hist), (Xv, Yv) = fitted
    assert hist["best_val_loss"] < 0.5 * hist["initial_val_loss"]
    assert len(hist["val_loss"]) == hist["epochs"] and hist["epochs"] <= 150
    m = cs.one_step_rmse(model, Xv, Yv)
    assert m["q_mean_rad"] < m["hold_baseline"]["q_mean_rad"]


@pytest.mark.slow
def test_delta_model_is_identity_ish_at_init():
    # Δ-prediction: an untrained net predicts the mean change, so p_o(t+1) ≈ p_o(t) for tiny Δ
    X, Y = _synthetic(4)
    Y = X[:, :14] + 1e-4 * np.random.default_rng(0).normal(size=(len(X), 14)).astype(np.float32)
    model, _ = cs.fit(X, Y, X[:50], Y[:50], cs.CoarseSimConfig(max_epochs=1, eval_every=1))
    pred = np.asarray(model.predict(jnp.asarray(X[:, :14]), jnp.asarray(X[:, 14:])))
    assert np.max(np.abs(pred - X[:, :14])) < 0.01


@pytest.mark.slow
def test_checkpoint_round_trip_and_errors(fitted, tmp_path):
    (model, _), (Xv, _) = fitted
    cs.save(model, tmp_path / "m", {"note": "x"})
    back = cs.load(tmp_path / "m")
    p = jnp.asarray(Xv[:8, :14]), jnp.asarray(Xv[:8, 14:])
    np.testing.assert_allclose(np.asarray(back.predict(*p)), np.asarray(model.predict(*p)), rtol=1e-6)
    assert back.config == model.config and cs.metadata_of(tmp_path / "m") == {"note": "x"}
    (tmp_path / "m" / "params.npz").write_bytes(b"garbage")
    with pytest.raises(cs.CoarseSimFileError, match="corrupt"):
        cs.load(tmp_path / "m")
    with pytest.raises(cs.CoarseSimFileError, match="missing"):
        cs.load(tmp_path / "nothing")


@pytest.mark.slow
def test_open_loop_rmse(refs):
    ds = dd.record(lambda: rr.RealRobot(hidden_seed=0), refs, 2, 0.5, 0)
    X, Y = dd.transitions(ds)
    model, _ = cs.fit(X, Y, X, Y, cs.CoarseSimConfig(max_epochs=2, eval_every=1))
    m = cs.open_loop_rmse(model, ds)
    assert m["finite"] and len(m["q_rad"]) == 7 and m["n_points"] == int((ds.extras["n_reached"] - 1).sum())


# ------------------------------------------------------------------------------------------------
# Learned env
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env(fitted, refs):
    (model, _), _ = fitted
    return LearnedEnv.from_trajectory_set(model, refs)


@pytest.mark.slow
def test_learned_env_shapes_reward_truncation(env):
    u0 = jnp.full((14,), 0.5, jnp.float32)
    step = jax.jit(env.step)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0), 1)
    assert s.obs.shape == (env.obs_size,) and s.obs.dtype == jnp.float32
    L = int(env.bank_len[1])
    steps = []
    for _ in range(L - 1):
        s = step(s, u0)
        steps.append(s)
        r = float(s.reward)
        assert 0.0 <= r <= 1.0
        if bool(s.terminal | s.truncated):
            break
    assert len(steps) == L - 1 and bool(s.truncated) and not bool(s.terminal) and int(s.t) == L - 1
    # vmapped reset draws different trajectories; batched step keeps shapes
    sb = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 8))
    assert len(set(np.asarray(sb.traj).tolist())) > 1
    fin, cont = jax.vmap(env.step_autoreset)(sb, jnp.full((8, 14), 0.7, jnp.float32))
    assert fin.obs.shape == (8, 112) and cont.reward.shape == (8,)


@pytest.mark.slow
def test_learned_env_path_abort(fitted, refs):
    (model, _), _ = fitted
    e = LearnedEnv.from_trajectory_set(model, refs, path_tolerance=1e-6)
    s = e.step(e.reset(jax.random.PRNGKey(0), 0), jnp.full((14,), 1.0, jnp.float32))
    assert bool(s.terminal) and int(s.metrics["abort_reason"]) == ABORT_PATH


@pytest.mark.slow
def test_pretrain_runs_on_learned_env(env):
    from srcp_jax.agents import SACConfig
    from srcp_jax.training import PretrainConfig, Pretrainer, train

    pcfg = PretrainConfig(num_envs=4, num_seeds=1, total_env_steps=400, updates_per_iteration=2, batch_size=16,
                          learning_starts=40, replay_capacity=1000, eval_every=400, eval_episodes=2,
                          chunk_iterations=50, seed=0)
    res = train(Pretrainer(env, SACConfig(), pcfg, env))
    assert res.stopped == "done" and res.env_steps == 400
    assert np.isfinite(np.asarray(res.evals[-1][1]["eval/reward"])).all()


def test_ou_actions_are_the_recorders_corrections_and_datasets_compare(refs):
    """dynamics_data.ou_actions reproduces record_one's corrections (the env recorder relies on it);
    dynamics_data.compare (experiments/compare_dynamics_data.py): zero gap for identical data, a positive per-joint gap
    between two robots under identical commands, and a clear error when the corrections differ."""
    a = dd.record(lambda: rr.RealRobot(hidden_seed=0), refs, 2, 1.0, 3)
    b = dd.record(lambda: rr.RealRobot(hidden_seed=1), refs, 2, 1.0, 3)
    for i in range(2):
        L = int(refs.lengths[i])
        u, amp, tau = dd.ou_actions(L, 1.0, 3, i)
        np.testing.assert_array_equal(a.extras["u"][i, :L], u)
        assert amp == a.extras["amplitude"][i] and tau == a.extras["tau"][i]
    same = dd.compare(a, a)
    assert same["n_trajectories"] == 2 and max(same["q_rms_1e-3rad"]) == 0.0
    gap = dd.compare(a, b)
    assert len(gap["q_rms_1e-3rad"]) == 7 and min(gap["q_rms_1e-3rad"]) > 0.0
    assert gap["points"] == int(refs.lengths[:2].sum())
    # a trajectory aborted in one dataset (u padded with 0.5 after it) is compared up to the abort
    import copy

    cut = copy.deepcopy(b)
    cut.extras["n_reached"][1] = 5
    cut.extras["u"][1, 4:] = 0.5
    part = dd.compare(a, cut)
    assert part["points"] == int(refs.lengths[0]) + 5
    other = dd.record(lambda: rr.RealRobot(hidden_seed=0), refs, 2, 1.0, 4)
    with pytest.raises(ValueError, match="random corrections differ"):
        dd.compare(a, other)
