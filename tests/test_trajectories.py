"""Random reference trajectories: limits, rest, dt spacing, determinism, duration, file round trip
and error messages. One 50-trajectory set is generated once for the module."""

from __future__ import annotations

import dataclasses
import json
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import kinematics as kin
from srcp_jax import trajectories as tr

SEED = 123
N = 50
CFG = tr.TrajectoryConfig()


def _generate(n, seed, cfg=CFG, collision_fn=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # collision check skipped if model.py is absent
        return tr.generate_trajectories(cfg, n, seed, collision_fn)


@pytest.fixture(scope="module")
def ts():
    return _generate(N, SEED)


@pytest.fixture(scope="module")
def tip_fn():
    return jax.jit(jax.vmap(lambda q: kin.ee_point(q, CFG.tool_offset)))


# --------------------------------------------------------------------------- time parametrisation


def test_time_parametrize_hand_computed():
    """s0 moves 1 rad at limits 1.5 rad/s, 2 rad/s^2: acceleration-bound, T = sqrt(5.7735 / 2) = 1.699 s
    -> 34 steps of 0.05 s; velocity bound 1.875 / 1.5 = 1.25 s is looser."""
    wp = np.zeros((2, 7))
    wp[1, 0] = 1.0
    q, qd, qdd, steps = tr.time_parametrize(wp, 0.05, bf.QD_LIMIT, bf.QDD_LIMIT)
    assert q.shape == (35, 7) and list(steps) == [0, 34]
    assert q[17, 0] == pytest.approx(0.5)  # symmetric profile: half way at half time
    assert np.max(np.abs(qdd[:, 0])) <= 2.0
    assert np.max(np.abs(qdd[:, 0])) > 1.9  # and close to the bound
    assert np.max(qd[:, 0]) == pytest.approx(1.875 / 1.7, rel=1e-9)  # peak at tau = 1/2 is sampled
    np.testing.assert_array_equal(q[:, 1:], 0.0)
    np.testing.assert_array_equal(qd[[0, -1]], 0.0)
    np.testing.assert_array_equal(qdd[[0, -1]], 0.0)
    # velocity-bound case: a slow joint limit makes the velocity term dominate
    q, *_ , steps = tr.time_parametrize(wp, 0.05, np.full(7, 0.5), bf.QDD_LIMIT)
    assert list(steps) == [0, int(np.ceil(1.875 / 0.5 / 0.05 - 1e-9))]


def test_time_parametrize_rejects_bad_waypoints():
    with pytest.raises(ValueError, match="waypoints must have shape"):
        tr.time_parametrize(np.zeros((1, 7)), 0.05, bf.QD_LIMIT, bf.QDD_LIMIT)
    with pytest.raises(ValueError, match="waypoints must have shape"):
        tr.time_parametrize(np.zeros((3, 6)), 0.05, bf.QD_LIMIT, bf.QDD_LIMIT)


def test_orientation_sampler_stays_in_cone():
    rng = np.random.default_rng(0)
    rot = tr.sample_orientations(rng, 2000, CFG)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    nominal = np.asarray(CFG.orientation_nominal) / np.linalg.norm(CFG.orientation_nominal)
    angle = np.arccos(np.clip(rot[:, :, 2] @ nominal, -1, 1))
    assert angle.max() <= CFG.orientation_cone + 1e-9
    assert angle.max() > 0.9 * CFG.orientation_cone  # the cap is filled


# --------------------------------------------------------------------------- generated set


@pytest.mark.slow
def test_shapes_and_metadata(ts):
    n, t_max = ts.q.shape[:2]
    assert n == N == len(ts)
    assert ts.qd.shape == ts.qdd.shape == (N, t_max, 7)
    assert ts.lengths.shape == (N,) and ts.mask.shape == (N, t_max)
    assert ts.lengths.max() == t_max
    np.testing.assert_array_equal(ts.mask, np.arange(t_max)[None] < ts.lengths[:, None])
    assert set(np.unique(ts.n_waypoints)) <= {3, 4, 5}
    assert len(np.unique(ts.n_waypoints)) >= 2
    m = ts.metadata
    assert m["seed"] == SEED and m["n"] == N and m["version"] == CFG.version
    assert m["config"] == CFG.to_dict() and m["dt"] == 0.05
    assert m["region"]["lo"] == list(CFG.region_lo)
    assert m["limits"]["qdd_limit"] == bf.QDD_LIMIT.tolist()
    assert "collision_check" in m["generator"] and m["generator"]["trajectories_per_s"] > 0
    json.dumps(m)  # serialisable


@pytest.mark.slow
def test_limits_respected(ts):
    tr.validate_trajectory(ts.q, ts.qd, ts.lengths, ts.qdd, dt=ts.dt)  # raises on any violation
    valid = ts.mask[..., None]
    assert np.all(np.where(valid, ts.q, 0.0) >= bf.Q_LOWER) and np.all(np.where(valid, ts.q, 0.0) <= bf.Q_UPPER)
    vel, acc = CFG.velocity_limits(), CFG.acceleration_limits()
    assert np.all(np.abs(ts.qd).max(axis=(0, 1)) <= vel * (1 + 1e-9))
    assert np.all(np.abs(ts.qdd).max(axis=(0, 1)) <= acc * (1 + 1e-9))
    # The quintic uses the limits: some joint comes near the acceleration bound in most trajectories.
    peak = np.abs(ts.qdd).max(axis=1) / acc
    assert np.median(peak.max(axis=1)) > 0.8


@pytest.mark.slow
def test_start_and_end_at_rest(ts):
    idx = np.arange(N)
    last = ts.lengths - 1
    for a in (ts.qd, ts.qdd):
        np.testing.assert_array_equal(a[:, 0], 0.0)
        np.testing.assert_array_equal(a[idx, last], 0.0)
    # padding holds the final pose at rest
    for i in range(N):
        np.testing.assert_array_equal(ts.q[i, last[i]:], np.broadcast_to(ts.q[i, last[i]], ts.q[i, last[i]:].shape))
        np.testing.assert_array_equal(ts.qd[i, last[i]:], 0.0)


@pytest.mark.slow
def test_dt_spacing_and_waypoints(ts):
    dt = ts.dt
    assert dt == 0.05
    for i in range(N):
        t = ts.trajectory(i)
        q, qd, qdd = t["q"], t["qd"], t["qdd"]
        # Samples are dt apart: trapezoidal integration of qd (and qdd) reproduces q (and qd).
        np.testing.assert_allclose(np.diff(q, axis=0), 0.5 * dt * (qd[1:] + qd[:-1]), atol=2e-3)
        np.testing.assert_allclose(np.diff(qd, axis=0), 0.5 * dt * (qdd[1:] + qdd[:-1]), atol=2e-2)
        # Waypoints are hit exactly, at their sample index, in order; the trajectory starts and ends on them.
        steps = t["waypoint_steps"]
        assert steps[0] == 0 and steps[-1] == q.shape[0] - 1 and np.all(np.diff(steps) > 0)
        np.testing.assert_array_equal(q[steps], t["waypoints_q"])
        # At a waypoint the arm is at rest (rest-to-rest segments).
        np.testing.assert_allclose(qd[steps], 0.0, atol=1e-12)
    np.testing.assert_allclose(ts.durations, (ts.lengths - 1) * dt)


@pytest.mark.slow
def test_waypoints_reach_their_poses_in_region(ts, tip_fn):
    k = ts.waypoints_q.shape[1]
    tips = np.asarray(tip_fn(jnp.asarray(ts.waypoints_q.reshape(-1, 7)))).reshape(N, k, 3)
    valid = np.arange(k)[None] < ts.n_waypoints[:, None]
    err = np.linalg.norm(tips - ts.waypoint_pos, axis=-1)[valid]
    assert err.max() <= CFG.ik_pos_tol * 1.01
    lo, hi = np.asarray(CFG.region_lo), np.asarray(CFG.region_hi)
    pos = ts.waypoint_pos[valid]
    assert np.all(pos >= lo) and np.all(pos <= hi)
    # orientations: the hand's +z at the waypoint is within tolerance of the target's
    _, rots = jax.vmap(kin.hand_pose)(jnp.asarray(ts.waypoints_q.reshape(-1, 7)))
    z = np.asarray(rots).reshape(N, k, 3, 3)[..., 2][valid]
    z_target = ts.waypoint_rot[..., 2][valid]
    assert np.all(np.arccos(np.clip(np.sum(z * z_target, -1), -1, 1)) <= CFG.ik_rot_tol * 1.01)


@pytest.mark.slow
def test_mean_duration_matches_paper(ts):
    mean = float(ts.durations.mean())
    steps = float((ts.lengths - 1).mean())
    rate = ts.metadata["generator"]["trajectories_per_s"]
    print(f"\nmean duration of {N} trajectories: {mean:.2f} s ({steps:.1f} policy steps; paper: 118), "
          f"std {ts.durations.std():.2f} s, generation {rate:.1f} trajectories/s")
    assert 4.5 <= mean <= 7.5


@pytest.mark.slow
def test_deterministic_and_prefix_stable(ts):
    again = _generate(8, SEED)
    for f in tr._ARRAY_FIELDS:
        a, b = getattr(again, f), getattr(ts, f)
        if f in ("q", "qd", "qdd", "mask"):
            b = b[:, : a.shape[1]]
        np.testing.assert_array_equal(a, b[:8], err_msg=f)
    other = _generate(8, SEED + 1)
    assert not np.array_equal(other.waypoints_q, ts.waypoints_q[:8])
    assert not np.array_equal(other.lengths, ts.lengths[:8])


@pytest.mark.slow
def test_collision_fn_is_honoured(tip_fn):
    """A fake obstacle: everything with the tool point below z = 0 'collides'."""
    calls = []

    def below_zero(q):
        calls.append(q.shape)
        padded = np.zeros((4096, 7), np.float32)  # one shape: one compile
        padded[: len(q)] = q
        return np.asarray(tip_fn(jnp.asarray(padded)))[: len(q), 2] < 0.0

    out = tr.generate_trajectories(CFG, 5, seed=7, collision_fn=below_zero)
    assert calls and out.metadata["generator"]["collision_check"] == "collision_fn argument"
    for i in range(len(out)):
        assert not below_zero(out.trajectory(i)["q"]).any()
    assert np.all(out.waypoint_pos[..., 2] >= -CFG.ik_pos_tol)


@pytest.mark.slow
def test_missing_collision_checker_is_recorded(monkeypatch):
    monkeypatch.setitem(sys.modules, "srcp_jax.model", None)  # makes the import fail
    with pytest.warns(RuntimeWarning, match="collision checking skipped"):
        out = tr.generate_trajectories(CFG, 2, seed=3)
    assert out.metadata["generator"]["collision_check"].startswith("skipped")


# --------------------------------------------------------------------------- persistence


@pytest.mark.slow
def test_save_load_round_trip_exact(ts, tmp_path):
    extra = {"baseline_mu": np.random.default_rng(0).normal(size=(N, 7)), "baseline_sigma": np.arange(N, dtype=float)}
    ts2 = dataclasses.replace(ts, extras=extra, metadata={**ts.metadata, "note": {"who": "test", "k": [1, 2]}})
    path = ts2.save(tmp_path / "set.npz")
    assert path.is_file() and path.with_suffix(".json").is_file()
    back = tr.load(path)
    for f in tr._ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(back, f), getattr(ts2, f), err_msg=f)
        assert getattr(back, f).dtype == getattr(ts2, f).dtype, f
    assert set(back.extras) == set(extra)
    for k, v in extra.items():
        np.testing.assert_array_equal(back.extras[k], v)
    meta = {k: v for k, v in back.metadata.items() if k not in ("format_version", "extras_keys")}
    expect = {k: v for k, v in ts2.metadata.items() if k not in ("format_version", "extras_keys")}
    assert meta == expect
    assert tr.TrajectorySet.load(path, expected_version=CFG.version).metadata["seed"] == SEED
    sub = back.subset([1, 3])
    np.testing.assert_array_equal(sub.q[1, : sub.lengths[1]], back.q[3, : back.lengths[3]])
    assert sub.extras["baseline_sigma"].tolist() == [1.0, 3.0]


def _arrays(ts):
    arrays = {f: np.array(getattr(ts, f)) for f in tr._ARRAY_FIELDS}
    meta = dict(ts.metadata, format_version=tr.FORMAT_VERSION, extras_keys=[])
    return arrays, meta


def _write(path, arrays, meta):
    np.savez(path, metadata_json=np.array(json.dumps(meta)), **arrays)
    return path


@pytest.fixture(scope="module")
def small(ts):
    return ts.subset(range(3))


def test_load_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        tr.load(tmp_path / "nope.npz")


@pytest.mark.slow
def test_load_corrupt_and_truncated(small, tmp_path):
    path = small.save(tmp_path / "ok.npz")
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(tr.TrajectoryFileError, match="corrupt or truncated"):
        tr.load(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"this is not a zip file" * 10)
    with pytest.raises(tr.TrajectoryFileError, match="corrupt or truncated"):
        tr.load(tmp_path / "junk.npz")


@pytest.mark.slow
def test_load_missing_array(small, tmp_path):
    arrays, meta = _arrays(small)
    del arrays["qd"]
    with pytest.raises(tr.TrajectoryFileError, match=r"missing arrays \['qd'\]"):
        tr.load(_write(tmp_path / "m.npz", arrays, meta))


@pytest.mark.slow
def test_load_wrong_shape(small, tmp_path):
    arrays, meta = _arrays(small)
    arrays["qdd"] = arrays["qdd"][:, :, :6]
    with pytest.raises(tr.TrajectoryFileError, match="'qdd' has shape"):
        tr.load(_write(tmp_path / "s.npz", arrays, meta))


@pytest.mark.slow
def test_load_nan(small, tmp_path):
    arrays, meta = _arrays(small)
    arrays["q"][1, 5, 2] = np.nan
    with pytest.raises(tr.TrajectoryFileError, match=r"non-finite value \(nan\) in q: trajectory 1, time index 5.*left_e0"):
        tr.load(_write(tmp_path / "n.npz", arrays, meta))


@pytest.mark.slow
def test_load_out_of_limits(small, tmp_path):
    arrays, meta = _arrays(small)
    arrays["q"][2, 7, 3] = bf.Q_UPPER[3] + 0.1
    with pytest.raises(tr.TrajectoryFileError, match=r"outside limits.*trajectory 2, time index 7.*left_e1.*above upper"):
        tr.load(_write(tmp_path / "l.npz", arrays, meta))


@pytest.mark.slow
def test_load_version_mismatch(small, tmp_path):
    arrays, meta = _arrays(small)
    meta["format_version"] = "srcp_jax.trajectories/0"
    with pytest.raises(tr.TrajectoryFileError, match="format version mismatch"):
        tr.load(_write(tmp_path / "v.npz", arrays, meta))
    path = small.save(tmp_path / "g.npz")
    with pytest.raises(tr.TrajectoryFileError, match="generator version mismatch"):
        tr.load(path, expected_version="srcp-traj-0")


# --------------------------------------------------------------------------- validation and names


def test_validate_trajectory_messages():
    q = np.tile(bf.NEUTRAL_Q, (10, 1))
    qd = np.zeros_like(q)
    tr.validate_trajectory(q, qd)
    with pytest.raises(ValueError, match=r"q must have shape \(T, 7\) or \(N, T, 7\), got \(10, 6\)"):
        tr.validate_trajectory(q[:, :6], qd[:, :6])
    with pytest.raises(ValueError, match=r"qd has shape \(9, 7\), expected \(10, 7\)"):
        tr.validate_trajectory(q, qd[:9])
    bad = q.copy()
    bad[4, 6] = np.nan
    with pytest.raises(ValueError, match=r"non-finite value \(nan\) in q: time index 4 \(0.200 s\), joint left_w2"):
        tr.validate_trajectory(bad, qd, dt=0.05)
    bad = q.copy()
    bad[3, 1] = bf.Q_LOWER[1] - 0.01
    with pytest.raises(ValueError, match=r"outside limits in q: time index 3, joint left_s1.*below lower"):
        tr.validate_trajectory(bad, qd)
    fast = qd.copy()
    fast[2, 4] = -4.5
    with pytest.raises(ValueError, match=r"velocity limit exceeded in qd: time index 2, joint left_w0.*4.000000"):
        tr.validate_trajectory(q, fast)
    acc = qd.copy()
    acc[8, 0] = 2.5
    with pytest.raises(ValueError, match=r"acceleration limit exceeded in qdd: time index 8, joint left_s0"):
        tr.validate_trajectory(q, qd, qdd=acc)
    # per-joint limits by name; padded batches only check t < length
    with pytest.raises(ValueError, match="joint left_e1"):
        tr.validate_trajectory(q, qd + 0.2, vel_limit={"e1": 0.1})
    batch = np.stack([q, q])
    batch_qd = np.zeros_like(batch)
    batch_qd[1, 9, 0] = 99.0
    tr.validate_trajectory(batch, batch_qd, lengths=np.array([10, 9]))
    with pytest.raises(ValueError, match="trajectory 1, time index 9"):
        tr.validate_trajectory(batch, batch_qd, lengths=np.array([10, 10]))
    with pytest.raises(ValueError, match=r"lengths\[0\] = 11 is outside"):
        tr.validate_trajectory(batch, batch_qd, lengths=np.array([11, 9]))
    moving = qd.copy()
    moving[0, 2] = 0.1
    with pytest.raises(ValueError, match="not at rest"):
        tr.validate_trajectory(q, moving, rest_tol=1e-9)


@pytest.mark.slow
def test_joint_names(ts):
    np.testing.assert_array_equal(ts.joint("left_e1"), ts.q[..., 3])
    np.testing.assert_array_equal(ts.joint("w2", "qd"), ts.qd[..., 6])
    with pytest.raises(KeyError, match="unknown joint name 'left_x9'"):
        ts.joint("left_x9")
    with pytest.raises(KeyError, match="unknown joint name 'elbow'"):
        tr.TrajectoryConfig(joint_speed_fraction={"elbow": 0.5})
    with pytest.raises(KeyError, match="unknown joint name 's9'"):
        tr.joint_vector({"s9": 1.0})
    cfg = tr.TrajectoryConfig(joint_speed_fraction={"s1": 0.5, "left_w2": 0.8})
    np.testing.assert_allclose(cfg.speed_fractions(), [1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 0.8])
    assert tr.TrajectoryConfig.from_dict(cfg.to_dict()) == cfg


def test_config_validation():
    with pytest.raises(ValueError, match="speed_fraction"):
        tr.TrajectoryConfig(speed_fraction=1.5)
    with pytest.raises(ValueError, match="region_lo"):
        tr.TrajectoryConfig(region_lo=(1.0, 0.0, 0.0), region_hi=(0.5, 1.0, 1.0))
    with pytest.raises(ValueError, match="unknown TrajectoryConfig fields"):
        tr.TrajectoryConfig.from_dict({"bogus": 1})


# --------------------------------------------------------------------------- named sets


@pytest.mark.slow
def test_standard_sets(tmp_path, monkeypatch):
    assert tr.TEST_SET_SEED == 20220523
    seeds = {tr.standard_seed("test"), tr.standard_seed("validation"), tr.standard_seed("train"), tr.standard_seed("train", 1)}
    assert len(seeds) == 4
    with pytest.raises(KeyError, match="unknown standard set"):
        tr.standard_set("holdout")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        first = tr.standard_set("validation", n=3, cache_dir=tmp_path)
    files = list(tmp_path.glob("validation_n3_seed*.npz"))
    assert len(files) == 1
    assert first.metadata["seed"] == tr.VALIDATION_SEED and first.metadata["standard_set"]["name"] == "validation"

    def no_generation(*a, **k):
        raise AssertionError("should have loaded the cache")

    monkeypatch.setattr(tr, "generate_trajectories", no_generation)
    again = tr.standard_set("validation", n=3, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.q, first.q)
