"""The CPU "real robot" (srcp_jax.real_robot): spring statics, hidden mismatch, payload, safety
layer, fault injection, input errors, and rotor/serial agreement."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import controller as ctl
from srcp_jax import evaluation as ev
from srcp_jax import kinematics as kin
from srcp_jax import model as M
from srcp_jax import real_robot as rr

Z = np.zeros(7)
N = bf.NEUTRAL_Q
P = M.ArmParams()
K = np.asarray(P.sea_stiffness)


def _deflection(robot):
    """q_motor - q_link, the SEA deflection (positive: the motor is ahead in +q)."""
    qpos, idx = robot._d.qpos, robot._idx
    return qpos[idx.motor_qpos] - idx.link_q(qpos)


def _static_load(q):
    """What the SEAs carry at rest at link angles q: nominal gravity torque minus the assist spring."""
    g = ctl.NominalDynamicsCPU().gravity(q)[0]
    spring = np.zeros(7)
    spring[1] = -P.s1_spring_stiffness * (q[1] - P.s1_spring_ref)
    return g - spring


# ------------------------------------------------------------------ statics of the springs


def test_s1_negative_raises_the_arm():
    """Sign convention used below: S1 < 0 lifts the straight arm (hand higher)."""
    up = np.array([0.0, -0.1, 0, 0, 0, 0, 0])
    assert float(kin.hand_pose(up)[0][2]) > float(kin.hand_pose(Z)[0][2])


def test_spring_deflection_under_gravity_at_reset():
    """Arm straight out (q = 0): S1 holds 52.9 Nm of gravity, the assist spring 20 (0 + 1.85) =
    37 Nm of it, the SEA the rest: (52.9 - 37) / 843 = 0.0188 rad, with the motor ahead in the
    raising (negative) direction. E1: 15.6 / 843 = 0.0185 rad, also negative."""
    robot = rr.RealRobot(hidden_seed=None)
    rd = robot.reset(Z, settle_s=0.0)
    defl = _deflection(robot)
    # expected from the nominal (URDF) masses; the flexible model's 0.1 g rotor leaves add < 1e-5 rad
    np.testing.assert_allclose(defl, _static_load(Z) / K, atol=1e-5)
    assert defl[1] == pytest.approx(-(52.88 - 37.0) / 843, abs=2e-4)
    assert defl[3] == pytest.approx(-15.61 / 843, abs=2e-4)
    assert defl[1] < 0 and defl[3] < 0
    np.testing.assert_allclose(rd.q, Z, atol=1e-12)  # the links start exactly at q0, at rest
    np.testing.assert_array_equal(rd.qd, Z)
    mujoco.mj_forward(robot._m, robot._d)
    assert np.abs(robot._idx.link_qd(robot._d.qacc)).max() < 1e-4  # a static equilibrium


def test_link_stays_near_q0_under_control():
    """After 1.5 s of holding q0 the arm is at rest; the deflection still equals the static load at
    the actual link angles, and the link sits where the vendor's PD balances its own spring-estimate
    error: kp (q0 - q) + ff = load(q) with ff = G_nom(q0) - spring_est(q0) (S1: ~ -0.015 rad)."""
    robot = rr.RealRobot(hidden_seed=None)
    rd = robot.reset(Z, settle_s=1.5)
    q = rd.q
    assert np.abs(rd.qd).max() < 1e-3
    np.testing.assert_allclose(_deflection(robot), _static_load(q) / K, atol=1e-4)
    assert np.abs(q).max() < 0.02
    np.testing.assert_allclose(np.delete(q, 1), 0.0, atol=1e-3)
    cfg = robot.controller
    nominal = ctl.NominalDynamicsCPU()
    ff = nominal.gravity(Z)[0] - ctl.s1_spring_estimate(cfg, Z[None])[0]
    q_s1 = 0.0
    for _ in range(20):  # fixed point of kp (0 - q) = load(q) - ff on S1
        q_s1 = (ff[1] - _static_load(np.array([0, q_s1, 0, 0, 0, 0, 0]))[1]) / cfg.kp[1]
    assert q_s1 == pytest.approx(-0.0151, abs=5e-4)
    assert q[1] == pytest.approx(q_s1, abs=5e-4)


# ------------------------------------------------------------------ hidden parameters, payload


def test_hidden_parameters_per_seed():
    h0, h0b, h1 = (rr.RealRobot(hidden_seed=s)._hidden_for_tests() for s in (0, 0, 1))
    assert h0 == h0b
    assert h0["params"] != h1["params"]
    for f in ("link_mass_scale", "sea_stiffness", "sea_damping", "rotor_inertia", "motor_viscous", "motor_coulomb"):
        assert not np.allclose(getattr(h0["params"], f), getattr(h1["params"], f)), f
        assert not np.allclose(getattr(h0["params"], f), getattr(P, f)), f
    dist = rr.HiddenDistribution()
    for h in (h0, h1):
        assert dist.latency_ms[0] <= h["latency_steps"] <= dist.latency_ms[1]
        assert h["noise_q"] == dist.encoder_noise_q and h["noise_qd"] == dist.encoder_noise_qd
        k = np.asarray(h["params"].sea_stiffness) / K
        assert np.all((k >= dist.sea_stiffness[0]) & (k <= dist.sea_stiffness[1]))


def test_hidden_switches():
    none = rr.RealRobot(hidden_seed=None)._hidden_for_tests()
    assert none["params"] == P and none["latency_steps"] == 0 and none["noise_q"] == 0.0
    no_mismatch = rr.RealRobot(hidden_seed=0, mismatch=False)._hidden_for_tests()
    assert no_mismatch["params"] == P
    assert no_mismatch["latency_steps"] == rr.RealRobot(hidden_seed=0)._hidden_for_tests()["latency_steps"]
    quiet = rr.RealRobot(hidden_seed=0, noise=False, latency=False)._hidden_for_tests()
    assert quiet["latency_steps"] == 0 and quiet["noise_q"] == 0.0


def test_payload_adds_mass():
    light, heavy = rr.RealRobot(hidden_seed=5), rr.RealRobot(hidden_seed=5, payload_kg=0.9)
    assert heavy._m.body_mass.sum() - light._m.body_mass.sum() == pytest.approx(0.9, abs=1e-9)
    assert heavy._hidden_for_tests()["params"].payload_mass == 0.9
    # the payload pulls the hand down: the S1/E1 springs deflect further
    light.reset(Z, settle_s=0.0)
    heavy.reset(Z, settle_s=0.0)
    assert _deflection(heavy)[1] < _deflection(light)[1] < 0


def test_encoder_noise_only_with_hidden_seed():
    robot = rr.RealRobot(hidden_seed=2, seed=0)
    rd = robot.reset(N)
    q_true, _ = robot.true_state()
    diff = rd.q - q_true
    assert 0 < np.abs(diff).max() < 5 * rr.HiddenDistribution().encoder_noise_q


# ------------------------------------------------------------------ safety layer


def test_path_tolerance_abort_and_stop():
    robot = rr.RealRobot(hidden_seed=None)
    robot.reset(N)
    far = N.copy()
    far[0] += 0.5  # > 0.35 rad from where the arm can get in 50 ms
    rd = robot.step(far, Z)
    assert rd.aborted
    assert "path tolerance" in rd.abort_reason and "left_s0" in rd.abort_reason
    assert np.all(np.isfinite(rd.q))  # the reading at the abort (rd.t includes the 0.5 s safe_stop hold)
    with pytest.raises(RuntimeError, match="reset"):
        robot.step(N, Z)
    robot.reset(N)  # reset re-arms the robot
    assert not robot.step(N, Z).aborted


# Regression: the first calibrated gains (Kd = 0.05 s * Kp) had a saturation limit cycle here;
# Kd was re-chosen from a linearised two-mass stability analysis over the hidden ranges.
@pytest.mark.slow
def test_safe_stop_leaves_a_resting_arm_at_rest():
    robot = rr.RealRobot(hidden_seed=None)
    robot.reset(N, settle_s=2.0)
    assert np.abs(robot.true_state()[1]).max() < 1e-4
    robot.safe_stop(hold_s=3.0)
    assert np.abs(robot.true_state()[1]).max() < 0.01
    for seed in (0, 2):  # seed 2 oscillated under the old gains
        robot = rr.RealRobot(hidden_seed=seed)
        robot.reset(N, settle_s=2.0)
        robot.safe_stop(hold_s=3.0)
        assert np.abs(robot.true_state()[1]).max() < 0.01


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        rr.RealRobot(hidden_seed=None).step(N, Z)


@pytest.mark.parametrize("which", ["q", "qd"])
def test_nan_command_aborts(which):
    robot = rr.RealRobot(hidden_seed=None)
    robot.reset(N)
    q, qd = N.copy(), Z.copy()
    (q if which == "q" else qd)[2] = np.nan
    rd = robot.step(q, qd)
    assert rd.aborted and "non-finite" in rd.abort_reason
    assert np.all(np.isfinite(rd.q))
    with pytest.raises(RuntimeError):
        robot.step(N, Z)


def test_commands_outside_limits_are_clipped_not_executed():
    robot = rr.RealRobot(hidden_seed=None)
    q0 = N.copy()
    q0[3] = bf.Q_LOWER[3] + 0.01
    robot.reset(q0)
    cmd = q0.copy()
    cmd[3] = bf.Q_LOWER[3] - 0.2  # 0.21 rad away, but clipped to the limit
    rd = robot.step(cmd, Z)
    assert not rd.aborted
    assert rd.q[3] > bf.Q_LOWER[3] - 0.02


# ------------------------------------------------------------------ faults


def _smooth_run(robot, traj):
    log = ev.run_reference(robot, *traj)
    return log


def test_encoder_dropout_repeats_last_reading(short_traj):
    robot = rr.RealRobot(hidden_seed=1, faults=rr.Faults(encoder_dropout_prob=1.0))
    rd0 = robot.reset(short_traj[0][0])
    for t in range(1, 4):
        rd = robot.step(short_traj[0][t], short_traj[1][t])
        assert not rd.aborted
        np.testing.assert_array_equal(rd.q, rd0.q)  # every reading is stale
    assert np.abs(robot.true_state()[0] - rd0.q).max() > 1e-3  # while the arm did move


def test_encoder_nan_readings_do_not_crash(short_traj):
    robot = rr.RealRobot(hidden_seed=1, faults=rr.Faults(encoder_nan_prob=0.5), seed=3)
    log = _smooth_run(robot, short_traj)
    assert not log.aborted  # the safety layer watches the true state, not the readings
    bad = np.isnan(log.q_obs).all(axis=1)
    assert bad.any() and not bad.all()
    err = ev.episode_errors(log)  # metrics skip the missing readings
    assert np.isfinite(err["joint_err"]).all() and err["n_points"] == int((~bad[1:]).sum())


def test_latency_spikes_do_not_crash(short_traj):
    robot = rr.RealRobot(hidden_seed=1, faults=rr.Faults(latency_spike_prob=1.0, latency_spike_ms=20))
    log = _smooth_run(robot, short_traj)
    assert not log.aborted and np.isfinite(log.q_obs).all()


def test_torque_limit_scale(slow_traj):
    robot = rr.RealRobot(hidden_seed=None, faults=rr.Faults(torque_limit_scale=0.3))
    np.testing.assert_allclose(robot._m.actuator_ctrlrange[:, 1], 0.3 * bf.EFFORT_LIMIT)
    log = _smooth_run(robot, slow_traj)
    assert np.isfinite(log.q_obs[: log.n_reached]).all()
    if log.aborted:
        assert log.abort_reason
    # 15 Nm cannot hold S1 against the ~20 Nm the neutral pose needs: the arm sags (S1 grows)
    full = _smooth_run(rr.RealRobot(hidden_seed=None), slow_traj)
    assert log.q_obs[1, 1] > full.q_obs[1, 1] + 0.02


# ------------------------------------------------------------------ input errors


@pytest.mark.parametrize("kg", [-0.1, float("nan"), float("inf")])
def test_bad_payload(kg):
    with pytest.raises(ValueError, match="payload"):
        rr.RealRobot(hidden_seed=None, payload_kg=kg)


def test_bad_reset_and_step_arrays():
    robot = rr.RealRobot(hidden_seed=None)
    with pytest.raises(ValueError, match="7 finite"):
        robot.reset(np.zeros(6))
    with pytest.raises(ValueError, match="7 finite"):
        robot.reset(np.full(7, np.nan))
    with pytest.raises(ValueError, match="outside joint limits"):
        robot.reset(bf.Q_UPPER + 0.1)
    robot.reset(N)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        robot.step(np.zeros(6), Z)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        robot.step(N, np.zeros((1, 7)))


# ------------------------------------------------------------------ constructions agree


@pytest.mark.slow
def test_serial_construction_matches_rotor(slow_traj):
    """Both SEA constructions realise the same equations: reset is a static equilibrium in both
    (regression: the serial reset used to ignore the S1 assist spring, a 37 Nm kick) and the
    readings along the slow move agree (measured 2e-6 rad)."""
    logs = {}
    for c in ("rotor", "serial"):
        robot = rr.RealRobot(hidden_seed=None, construction=c)
        robot.reset(Z, settle_s=0.0)
        mujoco.mj_forward(robot._m, robot._d)
        assert np.abs(robot._idx.link_qd(robot._d.qacc)).max() < 1e-4, c
        np.testing.assert_allclose(_deflection(robot), _static_load(Z) / K, atol=1e-5)
        logs[c] = ev.run_reference(robot, *slow_traj)
    np.testing.assert_allclose(logs["serial"].q_obs, logs["rotor"].q_obs, atol=1e-4)
