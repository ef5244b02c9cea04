"""Iterative learning control (srcp_jax.ilc) on a tiny fake robot with a known response, whose
error after k iterations is computed by hand, plus the Q-filter, the bound, abort handling, and
one short trajectory on the real robot."""

from __future__ import annotations

import inspect
import os
import runpy

import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import ilc
from srcp_jax import real_robot as rr
from srcp_jax.real_robot import Reading

Q0 = bf.NEUTRAL_Q.copy()
A_MAX_Q = np.array([0.95 * 1.5 * 0.05 / 2] * 4 + [0.95 * 4.0 * 0.05 / 2] * 3)  # 0.035625, 0.095 rad
A_MAX_V = np.full(7, 0.95 * 2.0 * 0.05 / 2)  # 0.0475 rad/s


class FakeRobot:
    """Reading after the command for point t+1:  y(t+1) = q0 + g (u(t+1-d) - q0), where u(0) = q0
    is the reset pose and u(s) the point commanded for s: a pure gain g and a delay of d steps.
    Optionally aborts (like the safety layer) when joint 0 is commanded beyond `abort_above`."""

    def __init__(self, gain: float, delay: int = 0, abort_above: float = np.inf):
        self.g, self.d, self.abort_above = gain, delay, abort_above

    def reset(self, q0):
        self.q0 = np.asarray(q0, float).copy()
        self.u = [self.q0.copy()]
        return Reading(self.q0.copy(), np.zeros(7))

    def step(self, q_f, qd_f):
        self.u.append(np.asarray(q_f, float).copy())
        s = len(self.u) - 1 - self.d
        y = self.q0 + self.g * ((self.u[s] if s >= 0 else self.q0) - self.q0)
        if q_f[0] - self.q0[0] > self.abort_above:
            return Reading(y, np.zeros(7), aborted=True, abort_reason="fake path tolerance")
        return Reading(y, np.zeros(7))


def step_reference(T: int = 11, amp: float = 0.1):
    """q_r(0) = q0, q_r(t >= 1) = q0 + amp on every joint, at rest."""
    q = np.tile(Q0, (T, 1))
    q[1:] += amp
    return q, np.zeros((T, 7))


# ------------------------------------------------------------------ contraction, by hand


def test_pure_gain_contracts_by_one_minus_gL():
    # g = 0.8, L = 0.5, no delay, lead 0, no Q-filter: e_k(t) = (1 - gL)^k e_0(t) = 0.6^k * 0.02 rad
    # on every joint and point, so Σ_k = 7 * 0.02 * 0.6^k = 0.14, 0.084, 0.0504, 0.03024 rad.
    q, qd = step_reference()
    cfg = ilc.ILCConfig(iterations=3, gain_q=0.5, lead=0, q_cutoff_hz=None)
    log, sums = ilc.run_ilc(FakeRobot(0.8), q, qd, cfg)
    np.testing.assert_allclose(sums, [0.14, 0.084, 0.0504, 0.03024], rtol=1e-12)
    # the learned correction: δ_k = 0.02 L Σ_{i<k} 0.6^i -> δ_3 = 0.01 (1 + 0.6 + 0.36) = 0.0196 rad
    np.testing.assert_allclose(log.q_cmd[1:] - q[1:], 0.0196, rtol=1e-12)
    assert log.q_cmd[0].tolist() == q[0].tolist()


def test_delay_one_with_lead_one():
    # d = 1: point 1 answers the reset pose (error 0.1 on every joint, never correctable); points
    # 2..10 contract as above. Σ_k = 7 (0.1 + 9 * 0.02 * 0.6^k) / 10 = 0.07 + 0.126 * 0.6^k.
    q, qd = step_reference(T=11)
    cfg = ilc.ILCConfig(iterations=3, gain_q=0.5, lead=1, q_cutoff_hz=None)
    _, sums = ilc.run_ilc(FakeRobot(0.8, delay=1), q, qd, cfg)
    np.testing.assert_allclose(sums, 0.07 + 0.126 * 0.6 ** np.arange(4), rtol=1e-12)


def test_factory_and_gain_one_is_deadbeat():
    # g L = 1: the error vanishes after one iteration (factory form of the robot argument)
    q, qd = step_reference()
    _, sums = ilc.run_ilc(lambda: FakeRobot(0.8), q, qd, ilc.ILCConfig(iterations=2, gain_q=1.25, lead=0,
                                                                        q_cutoff_hz=None))
    np.testing.assert_allclose(sums, [0.14, 0.0, 0.0], atol=1e-14)


# ------------------------------------------------------------------ Q-filter


def test_q_filter_dc_nyquist_and_cutoff():
    a = ilc.q_filter_alpha(4.0)
    assert a == pytest.approx(0.672624, abs=1e-6)  # the MDP's 4 Hz filter constant
    np.testing.assert_allclose(ilc.q_filter(np.full((60, 7), 0.3), 4.0), 0.3, rtol=1e-14)  # DC passes
    t = np.arange(200)
    nyq = np.cos(np.pi * t)[:, None] * np.ones(7)  # +1, -1, ...: 10 Hz
    y = ilc.q_filter(nyq, 4.0)
    # away from the ends each pass scales it by α / (2 - α) = 0.5067, both passes by 0.2568
    np.testing.assert_allclose(y[50:150], (a / (2 - a)) ** 2 * nyq[50:150], atol=1e-9)
    # at the cut-off the pair has gain 1/2 (each pass 1/√2) and, being zero-phase, no shift
    x = np.cos(2 * np.pi * 4.0 * 0.05 * t)[:, None]
    np.testing.assert_allclose(ilc.q_filter(x, 4.0)[50:150], 0.5 * x[50:150], atol=1e-9)
    np.testing.assert_array_equal(ilc.q_filter(nyq, None), nyq)


# ------------------------------------------------------------------ bound and limits


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_corrections_stay_within_bound(scale):
    # g = 0.2 would need δ = 0.4 rad: the correction saturates at bound_scale * a_max
    b_q, b_v = ilc.correction_bounds(ilc.ILCConfig(bound_scale=scale))
    np.testing.assert_allclose(b_q, scale * A_MAX_Q, rtol=1e-6)
    np.testing.assert_allclose(b_v, scale * A_MAX_V, rtol=1e-6)
    q, qd = step_reference(T=21)
    cfg = ilc.ILCConfig(iterations=6, gain_q=1.0, lead=0, q_cutoff_hz=4.0, bound_scale=scale)
    log, _ = ilc.run_ilc(FakeRobot(0.2), q, qd, cfg)
    dq, dv = log.q_cmd - q, log.qd_cmd - qd
    assert np.all(np.abs(dq) <= b_q + 1e-12) and np.all(np.abs(dv) <= b_v + 1e-12)
    np.testing.assert_allclose(np.abs(dq[5:15]).max(0), b_q, rtol=1e-9)  # it does saturate
    # the commanded point never leaves the joint limits: a step to 5 mrad below the upper limits
    # that the arm only half follows asks for a correction of several cm rad beyond them
    q_lim = np.tile(bf.Q_UPPER - 0.1, (6, 1))
    q_lim[1:] = bf.Q_UPPER - 0.005
    log, _ = ilc.run_ilc(FakeRobot(0.5), q_lim, np.zeros((6, 7)), cfg.replace(iterations=2))
    assert np.all(log.q_cmd <= bf.Q_UPPER) and np.all(log.q_cmd[1:] == bf.Q_UPPER)


def test_derived_velocity_is_the_derivative_of_the_position_correction():
    q, qd = step_reference(T=21)
    log, _ = ilc.run_ilc(FakeRobot(0.8), q, qd, ilc.ILCConfig(iterations=2, gain_q=0.5, lead=0, q_cutoff_hz=2.0))
    d = log.extras["ilc"]
    _, b_v = ilc.correction_bounds(ilc.ILCConfig())
    # central differences (δ_q(t+1) - δ_q(t-1)) / (2 * 0.05 s) inside, clipped to the velocity bound
    np.testing.assert_allclose(d["delta_v"][1:-1], np.clip((d["delta_q"][2:] - d["delta_q"][:-2]) / 0.1, -b_v, b_v),
                               atol=1e-12)
    np.testing.assert_allclose(d["delta_v"][-1], (d["delta_q"][-1] - d["delta_q"][-2]) / 0.05, atol=1e-12)
    np.testing.assert_array_equal(log.qd_cmd[1:] - qd[1:], d["delta_v"][1:])


# ------------------------------------------------------------------ aborts


def test_abort_reverts_to_last_good_correction_and_halves_gain():
    # g = 0.5, L = 1, step 0.1 rad, abort when joint 0 is commanded more than 0.13 rad from q0.
    # By hand (joint 0, bound 0.035625): e_0 = 0.05; δ1 = clip(0.05) = 0.035625 -> 0.1356 abort;
    # δ2 = 0 + 0.5 * 0.05 = 0.025 -> ok, e_2 = 0.1 - 0.5 * 0.125 = 0.0375; δ3 = clip(0.025 + 0.5 * 0.0375)
    # = 0.035625 -> abort; δ4 = 0.025 + 0.25 * 0.0375 = 0.034375 -> abort; δ5 = 0.025 + 0.125 * 0.0375
    # = 0.0296875 -> ok.
    q, qd = step_reference()
    cfg = ilc.ILCConfig(iterations=5, gain_q=1.0, lead=0, q_cutoff_hz=None)
    log, sums = ilc.run_ilc(FakeRobot(0.5, abort_above=0.13), q, qd, cfg)
    info = log.extras["ilc"]
    assert info["aborted"] == [False, True, False, True, True, False]
    assert info["gain_scale"] == [1.0, 1.0, 0.5, 0.5, 0.25, 0.125]
    assert not log.aborted
    np.testing.assert_allclose(log.q_cmd[1:, 0] - q[1:, 0], 0.0296875, rtol=1e-12)
    assert sums[0] == pytest.approx(7 * 0.05)


# ------------------------------------------------------------------ config / CLI errors


def test_config_validation():
    for kw, msg in [({"iterations": -1}, "iterations"), ({"lead": 1.5}, "lead"), ({"q_cutoff_hz": 10.0}, "Nyquist"),
                    ({"gain_q": -0.1}, "gain_q"), ({"gain_q": (1.0, 2.0)}, None), ({"bound_scale": 0}, "bound"),
                    ({"velocity_mode": "x"}, "velocity_mode")]:
        with pytest.raises(ValueError, match=msg):
            ilc.ILCConfig(**kw)
    assert ilc.ILCConfig(gain_q=0.3).gain_q == (0.3,) * 7


def test_cli_rejects_bad_values(capsys):
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "ilc_baseline.py")
    main = runpy.run_path(path)["main"]  # the script is an entry point, run from its file
    for argv, msg in [(["--trajectories", "train"], "invalid choice"), (["--n", "0"], "count must be finite and > 0"),
                      (["--payload", "-1"], "payload (kg) must be finite and >= 0"), (["--iterations", "x"], "not an integer"),
                      (["--cutoff", "11"], "Nyquist"), (["--gain-q", "nan"], "gain")]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert msg in capsys.readouterr().err


def test_ilc_never_reads_hidden_parameters():
    src = inspect.getsource(ilc)
    assert "_hidden_for_tests" not in src and "__hidden" not in src and "._d." not in src


# ------------------------------------------------------------------ the real robot


def test_real_robot_short_trajectory_improves(short_move):
    q, qd = short_move
    robot = rr.RealRobot(hidden_seed=0)
    robot._hidden_for_tests = None  # any use would raise: ILC must only reset/step and read encoders
    log, sums = ilc.run_ilc(robot, q, qd, ilc.ILCConfig(iterations=3))
    assert not any(log.extras["ilc"]["aborted"])
    assert sums[3] < 0.5 * sums[0], sums
    assert np.all(np.diff(sums) < 0), sums


@pytest.fixture(scope="module")
def short_move():
    """0.3 rad on every joint (W1 down) from neutral in 1.5 s: 31 points, minimum jerk."""
    n, T = 31, 1.5
    tau = np.linspace(0.0, 1.0, n)[:, None]
    d = 0.3 * np.array([1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0])
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
    return Q0 + s * d, ds * d
