"""Vendor controllers (srcp_jax.controller): Hermite interpolation, latency, feed-forward hold,
saturation, config validation, and closed-loop tracking on the CPU real robot."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import controller as ctl
from srcp_jax import evaluation as ev
from srcp_jax import real_robot as rr

CFG = ctl.ControllerConfig()
T = CFG.ref_dt  # 0.05 s
N = CFG.substeps  # 50


def _rand7(rng, scale=1.0):
    return rng.uniform(-scale, scale, 7)


# ------------------------------------------------------------------ Hermite interpolation


def test_hermite_endpoints_exact():
    rng = np.random.default_rng(0)
    q0, v0, q1, v1 = (_rand7(rng) for _ in range(4))
    q, qd, _ = ctl.hermite(q0, v0, q1, v1, T, np.array([0.0, T]))
    np.testing.assert_allclose(q[0], q0, atol=1e-15)
    np.testing.assert_allclose(qd[0], v0, atol=1e-13)
    np.testing.assert_allclose(q[1], q1, atol=1e-14)
    np.testing.assert_allclose(qd[1], v1, atol=1e-12)


def test_hermite_reproduces_parabola():
    """A cubic Hermite reproduces every polynomial of degree <= 3; for q = a + b t + c t^2 / 2 it
    gives qd = b + c t and the constant acceleration c at every sample."""
    a, b, c = np.linspace(-1, 1, 7), np.linspace(0.5, -0.5, 7), np.array([2.0, -1.0, 0.5, 3.0, -4.0, 0.0, 1.5])
    tau = np.arange(N) * CFG.inner_dt
    q, qd, qdd = ctl.hermite(a, b, a + b * T + 0.5 * c * T**2, b + c * T, T, tau)
    np.testing.assert_allclose(q, a + b * tau[:, None] + 0.5 * c * tau[:, None] ** 2, atol=1e-13)
    np.testing.assert_allclose(qd, b + c * tau[:, None], atol=1e-11)
    np.testing.assert_allclose(qdd, np.broadcast_to(c, (N, 7)), atol=1e-9)


def test_hermite_numpy_and_jax_agree():
    rng = np.random.default_rng(1)
    seg = tuple(_rand7(rng) for _ in range(4))
    tau = np.arange(N) * CFG.inner_dt
    out_np = ctl.hermite(*seg, T, tau)
    out_jx = ctl.hermite(*(jnp.asarray(x, jnp.float32) for x in seg), T, jnp.asarray(tau, jnp.float32), xp=jnp)
    for a, b in zip(out_np, out_jx):
        np.testing.assert_allclose(np.asarray(b), a, rtol=1e-4, atol=1e-3)


# ------------------------------------------------------------------ latency


def test_latency_shifts_reference():
    rng = np.random.default_rng(2)
    p0, p1, p2 = (_rand7(rng) for _ in range(3))
    v0, v1, v2 = (_rand7(rng, 0.5) for _ in range(3))
    prev, seg = (p0, v0, p1, v1), (p1, v1, p2, v2)
    lat = 4
    q0, qd0, qdd0 = ctl.segment_reference(CFG, prev, seg, 0)
    ql, qdl, qddl = ctl.segment_reference(CFG, prev, seg, lat)
    # after the latency: the undelayed reference, delayed by `lat` inner steps
    np.testing.assert_allclose(ql[lat:], q0[:-lat], atol=1e-12)
    np.testing.assert_allclose(qdl[lat:], qd0[:-lat], atol=1e-10)
    # during the latency: the tail of the previous segment, continuous into the new one
    tail = ctl.hermite(*prev, T, (np.arange(lat) + N - lat) * CFG.inner_dt)
    np.testing.assert_allclose(ql[:lat], tail[0], atol=1e-12)
    np.testing.assert_allclose(qdl[:lat], tail[1], atol=1e-10)
    np.testing.assert_allclose(ql[lat], p1, atol=1e-12)  # new segment starts where the old ended
    # zero latency: the segment itself, starting at its first point
    np.testing.assert_allclose(q0[0], p1, atol=1e-15)


def test_latency_traced_zero_equals_static_zero():
    """The MJX env passes latency as a traced int; 0 must give the plain segment."""
    rng = np.random.default_rng(3)
    prev, seg = tuple(_rand7(rng) for _ in range(4)), tuple(_rand7(rng) for _ in range(4))
    a = ctl.segment_reference(CFG, prev, seg, 0)
    b = ctl.segment_reference(CFG, prev, seg, jnp.int32(0), xp=jnp)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y), x, rtol=1e-4, atol=1e-3)


# ------------------------------------------------------------------ feed-forward and torques


@pytest.fixture(scope="module")
def nominal():
    return ctl.NominalDynamicsCPU()


def test_ff_period_zero_order_hold(nominal):
    rng = np.random.default_rng(4)
    seg = (bf.NEUTRAL_Q, _rand7(rng, 0.5), bf.NEUTRAL_Q + _rand7(rng, 0.05), _rand7(rng, 0.5))
    q_i, qd_i, qdd_i = ctl.segment_reference(CFG, seg, seg, 0)
    ff1 = ctl.feedforward_cpu(CFG, nominal, q_i, qd_i, qdd_i)
    cfg5 = CFG.replace(ff_period=5)
    ff5 = ctl.feedforward_cpu(cfg5, nominal, q_i, qd_i, qdd_i)
    assert ff5.shape == ff1.shape == (N, 7)
    for k in range(N):
        np.testing.assert_array_equal(ff5[k], ff1[5 * (k // 5)])  # held for 5 steps
    assert not np.allclose(ff1[1], ff1[0])  # ff_period=1 really recomputes


def test_feedforward_is_id_minus_spring_estimate(nominal):
    q = bf.NEUTRAL_Q[None]
    z = np.zeros((1, 7))
    ff = ctl.feedforward_cpu(CFG, nominal, q, z, z)[0]
    spring = -CFG.s1_spring_est_k * (bf.NEUTRAL_Q[1] - CFG.s1_spring_est_ref)  # -18 * 1.25 = -22.5 Nm
    assert spring == pytest.approx(-22.5)
    g = nominal.gravity(q)[0]
    np.testing.assert_allclose(ff, g - np.eye(7)[1] * spring)
    with pytest.raises(ValueError, match="ID controller"):
        ctl.feedforward_cpu(CFG.replace(kind="position_pd"), nominal, q, z, z)


def test_s1_spring_estimate_only_s1():
    q = np.tile(bf.NEUTRAL_Q, (3, 1))
    est = ctl.s1_spring_estimate(CFG, q)
    assert est.shape == (3, 7)
    np.testing.assert_array_equal(np.delete(est, 1, axis=1), 0.0)
    np.testing.assert_allclose(est[:, 1], -22.5)
    np.testing.assert_allclose(np.asarray(ctl.s1_spring_estimate(CFG, jnp.asarray(q), xp=jnp)), est, rtol=1e-6)


def test_feedback_laws_by_hand():
    ff = np.arange(7.0)
    q_i, qd_i = np.full(7, 0.01), np.full(7, 0.2)
    q, qd = np.zeros(7), np.full(7, 0.1)
    kp, kd = np.array(CFG.kp), np.array(CFG.kd)
    kv, kpv = np.array(CFG.kv), np.array(CFG.kpv)
    lim = np.array(CFG.effort_limit)
    np.testing.assert_allclose(ctl.feedback_torque(CFG, ff, q_i, qd_i, q, qd),
                               np.clip(ff + kp * 0.01 + kd * 0.1, -lim, lim))
    np.testing.assert_allclose(ctl.feedback_torque(CFG.replace(kind="position_pd"), ff, q_i, qd_i, q, qd),
                               np.clip(ff + kp * 0.01 - kd * 0.1, -lim, lim))
    np.testing.assert_allclose(ctl.feedback_torque(CFG.replace(kind="velocity_pd"), ff, q_i, qd_i, q, qd),
                               np.clip(ff + kv * (0.2 + kpv * 0.01 - 0.1), -lim, lim))


@pytest.mark.parametrize("kind", ctl.KINDS)
def test_saturation_at_effort_limits(kind):
    cfg = CFG.replace(kind=kind)
    z = np.zeros(7)
    big = np.full(7, 10.0)
    up = ctl.feedback_torque(cfg, z, big, big, z, z)
    down = ctl.feedback_torque(cfg, z, -big, -big, z, z)
    np.testing.assert_array_equal(up, bf.EFFORT_LIMIT)  # 50 Nm shoulder/elbow, 15 Nm wrist
    np.testing.assert_array_equal(down, -bf.EFFORT_LIMIT)
    np.testing.assert_array_equal(np.asarray(ctl.feedback_torque(cfg, jnp.asarray(z), big, big, z, z, xp=jnp)),
                                  np.float32(bf.EFFORT_LIMIT))


@pytest.mark.parametrize("kw, match", [
    ({"kind": "torque"}, "unknown controller kind"),
    ({"kp": (1.0,) * 6}, "kp"),
    ({"kd": (-1.0,) + (1.0,) * 6}, "kd"),
    ({"effort_limit": (np.nan,) * 7}, "effort_limit"),
    ({"ref_dt": 0.0505}, "whole multiple"),
    ({"ff_period": 0}, "ff_period"),
    ({"ff_period": 3}, "ff_period"),  # 3 does not divide the 50 inner steps
])
def test_bad_controller_config(kw, match):
    with pytest.raises(ValueError, match=match):
        ctl.ControllerConfig(**kw)


def test_config_round_trip():
    c = CFG.replace(kind="velocity_pd", ff_period=10)
    assert ctl.ControllerConfig.from_dict(c.to_dict()) == c
    assert c.config_hash() != CFG.config_hash()
    assert c.substeps == 50


# ------------------------------------------------------------------ closed-loop tracking
#
# On the noise-free nominal robot (hidden_seed=None) the ID controller's remaining error comes
# from what its rigid model lacks: (1) motor-side Coulomb friction Fc, which a PD loop can only
# fight with an offset of ~Fc/kp per joint while moving (S0: 1.0 Nm / 70 Nm/rad = 0.014 rad);
# (2) the imperfect S1 assist-spring estimate (18 Nm/rad about -1.80 instead of 20 about -1.85:
# 3.5 Nm at the neutral pose, / 280 Nm/rad = 0.0125 rad on S1 even at rest). So a slow move has
# Sigma ~ sum_j Fc_j/kp_j + 0.0125 = 0.052 rad at most (measured: 0.045); the 1e-2 rad one might
# hope for is below that friction floor. The fast move adds the dynamic (flexibility) error.


def _run(traj, kind="id"):
    robot = rr.RealRobot(hidden_seed=None, controller=CFG.replace(kind=kind))
    log = ev.run_reference(robot, *traj)
    return log, ev.episode_errors(log)


@pytest.fixture(scope="module")
def tracking(slow_traj, fast_traj):
    return {"slow": _run(slow_traj), "fast": _run(fast_traj), "slow_pd": _run(slow_traj, "position_pd")}


def _friction_floor():
    p = rr.model_lib.ArmParams()
    floor = np.array(p.motor_coulomb) / np.array(CFG.kp)
    q = bf.NEUTRAL_Q[1]
    true_spring = -p.s1_spring_stiffness * (q - p.s1_spring_ref)  # -26 Nm
    s1_est_err = abs(true_spring - (-CFG.s1_spring_est_k * (q - CFG.s1_spring_est_ref)))  # 3.5 Nm
    floor[1] += s1_est_err / CFG.kp[1]
    return floor


def test_slow_trajectory_tracks_closely(tracking):
    log, err = tracking["slow"]
    assert not log.aborted
    floor = _friction_floor()
    assert floor.sum() == pytest.approx(0.052, abs=1e-3)
    assert np.all(err["joint_err"] <= 1.1 * floor), (err["joint_err"], floor)
    assert err["joint_err"].sum() < 0.05  # measured 0.045 rad
    assert np.abs(log.q_obs - log.q_ref).max() < 0.03


def test_fast_trajectory_tracks_worse(tracking):
    slow, fast = tracking["slow"][1]["joint_err"].sum(), tracking["fast"][1]["joint_err"].sum()
    assert not tracking["fast"][0].aborted
    assert fast > 2.0 * slow, (fast, slow)  # measured 0.122 vs 0.045 rad (x2.7)


def test_id_beats_position_pd(tracking):
    id_err, pd_err = tracking["slow"][1]["joint_err"].sum(), tracking["slow_pd"][1]["joint_err"].sum()
    assert id_err < 0.9 * pd_err, (id_err, pd_err)  # measured 0.045 vs 0.053 rad
