"""Tracking metrics (srcp_jax.evaluation) on hand-made episode logs with hand-computed answers."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation as ev
from srcp_jax import kinematics as kin
from srcp_jax.real_robot import Reading

# Per-trajectory mean |error| per joint (rad) of three hand-made trajectories A, B, C.
MEANS = np.array([
    [0.02, 0.01, 0.00, 0.0, 0.0, 0.0, 0.01],  # A: sum 0.04
    [0.04, 0.01, 0.02, 0.0, 0.0, 0.0, 0.01],  # B: sum 0.08
    [0.03, 0.04, 0.01, 0.0, 0.0, 0.0, 0.01],  # C: sum 0.09
])
# By hand, in 1e-2 rad:
#   per joint mean: (2+4+3)/3 = 3, (1+1+4)/3 = 2, (0+2+1)/3 = 1, 0, 0, 0, 1
#   per joint SD (ddof=1): sqrt((1+1+0)/2) = 1, sqrt((1+1+4)/2) = sqrt(3) = 1.732, 1, 0, 0, 0, 0
#   Sigma: sums 4, 8, 9 -> mean 7, SD sqrt((9+1+4)/2) = sqrt(7) = 2.646
#   (the sum of the per-joint SDs would be 3.73: Sigma's SD is NOT that)
HAND_MEAN = [3.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0]
HAND_SD = [1.0, np.sqrt(3.0), 1.0, 0.0, 0.0, 0.0, 0.0]
HAND_SUM, HAND_SUM_SD = 7.0, np.sqrt(7.0)
PROFILE = np.array([0.5, 1.0, 1.5])  # row errors m * profile over t = 1..3 have mean m


def _log(mean_err, vel_err=0.0, t0_error=10.0, q_ref=None):
    """T = 4 rows: row 0 (after reset) carries a huge error that must be ignored; rows 1..3 have
    |q_obs - q_ref| = mean_err * (0.5, 1.0, 1.5) with alternating signs."""
    T = 4
    q_ref = np.tile(bf.NEUTRAL_Q, (T, 1)) if q_ref is None else q_ref
    qd_ref = np.full((T, 7), 0.1)
    sign = np.array([1.0, -1.0, 1.0])[:, None]
    q_obs = q_ref.copy()
    q_obs[0] += t0_error
    q_obs[1:] += sign * PROFILE[:, None] * mean_err
    qd_obs = qd_ref.copy()
    qd_obs[0] += t0_error
    qd_obs[1:] -= vel_err
    return ev.EpisodeLog(q_ref, qd_ref, q_obs, qd_obs, q_ref.copy(), qd_ref.copy(), T, False, "")


def test_episode_errors_exclude_t0():
    e = ev.episode_errors(_log(MEANS[1], vel_err=0.05))
    np.testing.assert_allclose(e["joint_err"], MEANS[1], atol=1e-15)
    np.testing.assert_allclose(e["joint_vel_err"], 0.05, atol=1e-15)
    assert e["n_points"] == 3 and e["aborted"] is False


def test_summarize_hand_computed():
    per = [ev.episode_errors(_log(m)) for m in MEANS]
    s = ev.summarize(per)
    np.testing.assert_allclose(s["per_joint_error_1e-2rad"], HAND_MEAN, atol=1e-12)
    np.testing.assert_allclose(s["per_joint_error_sd_1e-2rad"], HAND_SD, atol=1e-12)
    assert s["sum_error_1e-2rad"] == pytest.approx(HAND_SUM, abs=1e-12)
    assert s["sum_error_sd_1e-2rad"] == pytest.approx(HAND_SUM_SD, abs=1e-12)
    assert s["sum_error_sd_1e-2rad"] != pytest.approx(sum(HAND_SD))
    assert s["n_trajectories"] == 3 and s["aborts"] == 0
    assert "ee_error_cm" not in s


def test_summarize_single_trajectory_has_zero_sd():
    s = ev.summarize([ev.episode_errors(_log(MEANS[0]))])
    assert s["per_joint_error_sd_1e-2rad"] == [0.0] * 7 and s["sum_error_sd_1e-2rad"] == 0.0
    assert s["sum_error_1e-2rad"] == pytest.approx(4.0)


def test_format_table1_contains_numbers():
    s = ev.summarize([ev.episode_errors(_log(m)) for m in MEANS])
    table = ev.format_table1({"baseline": s, "again": s})
    lines = table.splitlines()
    assert lines[0] == "| Joint | baseline | again |"
    assert len(lines) == 2 + 7 + 1
    assert lines[2] == "| 1 (s0) | 3.00 ± 1.00 | 3.00 ± 1.00 |"
    assert lines[3] == "| 2 (s1) | 2.00 ± 1.73 | 2.00 ± 1.73 |"
    assert lines[8] == "| 7 (w2) | 1.00 ± 0.00 | 1.00 ± 0.00 |"
    assert lines[-1] == "| Σ | 7.00 ± 2.65 | 7.00 ± 2.65 |"


def test_aborted_episode_scored_over_reached_points():
    log = _log(MEANS[0])
    log.q_obs[2:] = np.nan  # as run_reference leaves the unreached rows
    log.n_reached, log.aborted, log.abort_reason = 2, True, "path tolerance: ..."
    e = ev.episode_errors(log)
    np.testing.assert_allclose(e["joint_err"], 0.5 * MEANS[0])  # only row 1 (profile 0.5)
    assert e["n_points"] == 1 and e["aborted"]
    never = _log(MEANS[2])
    never.n_reached, never.aborted = 1, True  # aborted on the first step: nothing to score
    e2 = ev.episode_errors(never)
    assert np.isnan(e2["joint_err"]).all() and e2["n_points"] == 0
    s = ev.summarize([ev.episode_errors(_log(MEANS[1])), e, e2])
    assert s["aborts"] == 2 and s["n_trajectories"] == 3
    # the unscorable trajectory is left out of the statistics: mean of B and the half of A
    np.testing.assert_allclose(s["per_joint_error_1e-2rad"], (MEANS[1] + 0.5 * MEANS[0]) / 2 * 100)


def test_missing_readings_are_skipped():
    log = _log(MEANS[0])
    log.q_obs[2] = np.nan  # encoder dropout at t = 2
    e = ev.episode_errors(log)
    np.testing.assert_allclose(e["joint_err"], MEANS[0] * (0.5 + 1.5) / 2)
    assert e["n_points"] == 2


@pytest.mark.parametrize("gripper", [False, True])
def test_ee_error(gripper):
    """Mean Euclidean EE distance between FK(q_obs) and FK(q_ref) over t >= 1, against the JAX chain."""
    ee = ev.EEKinematics(gripper=gripper)
    assert ee.name == ("gripper_tip" if gripper else "left_hand")
    log = _log(np.array([0.02, -0.03, 0.01, 0.04, 0.0, 0.02, 0.05]))
    offset = bf.GRIPPER_TOOL_OFFSET if gripper else 0.0
    with jax.enable_x64(True):
        fk = jax.vmap(lambda q: kin.ee_point(q, offset))
        d = np.linalg.norm(np.asarray(fk(jnp.asarray(log.q_obs[1:]))) - np.asarray(fk(jnp.asarray(log.q_ref[1:]))),
                           axis=1)
    e = ev.episode_errors(log, ee)
    assert e["ee_err"] == pytest.approx(d.mean(), abs=1e-9)
    assert 0.005 < e["ee_err"] < 0.2
    s = ev.summarize([e, ev.episode_errors(_log(np.zeros(7)), ee)])
    assert s["ee_error_cm"] == pytest.approx(d.mean() * 100 / 2, abs=1e-7)
    assert s["ee_error_sd_cm"] == pytest.approx(np.std([d.mean() * 100, 0.0], ddof=1), abs=1e-7)
    assert f"{s['ee_error_cm']:.2f} ± {s['ee_error_sd_cm']:.2f}" in ev.format_table2({"x": s})


class _StubRobot:
    """Reads back exactly what was commanded plus a fixed offset; records the commands."""

    def __init__(self, offset=0.01, abort_at=None):
        self.offset, self.abort_at, self.cmds, self.resets = offset, abort_at, [], []

    def reset(self, q0):
        self.resets.append(np.array(q0))
        return Reading(np.array(q0) + self.offset, np.zeros(7))

    def step(self, q_f, qd_f):
        self.cmds.append(np.array(q_f))
        aborted = self.abort_at is not None and len(self.cmds) == self.abort_at
        return Reading(np.array(q_f) + self.offset, np.array(qd_f), aborted=aborted,
                       abort_reason="path tolerance: stub" if aborted else "")


def _ramp(T=5):
    q = np.tile(bf.NEUTRAL_Q, (T, 1)) + 0.01 * np.arange(T)[:, None]
    return q, np.full((T, 7), 0.2)


def test_run_reference_episode_convention():
    q, qd = _ramp()
    robot = _StubRobot(offset=0.01)
    log = ev.run_reference(robot, q, qd)
    np.testing.assert_array_equal(robot.resets[0], q[0])
    np.testing.assert_array_equal(np.stack(robot.cmds), q[1:])  # baseline sends the uncorrected reference
    np.testing.assert_allclose(log.q_obs, q + 0.01)
    assert log.n_reached == 5 and not log.aborted
    np.testing.assert_allclose(ev.episode_errors(log)["joint_err"], 0.01)

    calls = []

    def corrector(t, rd, q_ref, qd_ref):
        calls.append((t, rd.q.copy()))
        return q_ref[t + 1] - 0.01, qd_ref[t + 1]

    log2 = ev.run_reference(_StubRobot(offset=0.01), q, qd, corrector)
    assert [c[0] for c in calls] == [0, 1, 2, 3]
    np.testing.assert_allclose(calls[0][1], q[0] + 0.01)  # sees the reading after reset
    np.testing.assert_allclose(log2.q_cmd[1:], q[1:] - 0.01)
    np.testing.assert_allclose(ev.episode_errors(log2)["joint_err"], 0.0, atol=1e-15)


def test_run_reference_stops_on_abort():
    q, qd = _ramp()
    log = ev.run_reference(_StubRobot(abort_at=2), q, qd)
    assert log.aborted and log.abort_reason == "path tolerance: stub"
    assert log.n_reached == 3
    assert np.isnan(log.q_obs[3:]).all() and np.isfinite(log.q_obs[:3]).all()


def test_evaluate_set_and_error_statistics():
    q, qd = _ramp(6)
    trajs = types.SimpleNamespace(q=np.stack([q, q]), qd=np.stack([qd, qd]), lengths=np.array([6, 4]))
    summary, per, logs = ev.evaluate_set(lambda: _StubRobot(offset=0.02), trajs)
    assert len(per) == 2 and len(logs) == 1 and logs[0].q_ref.shape == (6, 7)
    np.testing.assert_allclose(summary["per_joint_error_1e-2rad"], 2.0)
    assert summary["sum_error_1e-2rad"] == pytest.approx(14.0)
    assert summary["ee_error_cm"] > 0
    stats = ev.error_statistics([ev.run_reference(_StubRobot(offset=0.02), q, qd),
                                 ev.run_reference(_StubRobot(offset=0.04), q[:3], qd[:3])])
    # 5 points at 0.02 and 2 at 0.04: mean 0.18/7, SD (ddof 0) sqrt(10/49) * 0.02
    assert stats["n_points"] == 7
    np.testing.assert_allclose(stats["mu_q"], 0.18 / 7)
    np.testing.assert_allclose(stats["sd_q"], 0.02 * np.sqrt(10.0) / 7)
    np.testing.assert_allclose(stats["mu_v"], 0.0)
