"""The PI reference-correction law: hand-computed steps, the anti-windup clamp, the raw action,
the MDP action path, and one static hold on the real robot."""

import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation as ev
from srcp_jax import mdp
from srcp_jax import pi_law
from srcp_jax import real_robot as rr

CFG = mdp.MDPConfig()
AM = np.asarray(mdp.a_max(CFG))  # a_max,q = 0.95 * 2.0 * 0.05 / 2 = 0.035625 (shoulder, elbow joints)


def run_law(kp, ki, dqs, a_max_q=1.0):
    """(I(t), a_q(t)) for a sequence of Δq (scalars broadcast to 7 joints)."""
    integral = np.zeros(7)
    out = []
    for dq in dqs:
        integral, a = pi_law.pi_step(kp, ki, integral, np.full(7, dq), np.full(7, a_max_q))
        out.append((float(integral[0]), float(a[0])))
    return out


def test_constant_error_gives_integral_ramp():
    # Δq = 0.01 each step: I = 0.01 (t + 1), a = -0.1 * 0.01 - 0.2 * I = -0.003, -0.005, -0.007
    out = run_law(0.1, 0.2, [0.01] * 3)
    np.testing.assert_allclose([i for i, _ in out], [0.01, 0.02, 0.03], atol=1e-7)
    np.testing.assert_allclose([a for _, a in out], [-0.003, -0.005, -0.007], atol=1e-7)


def test_anti_windup_clamps_and_releases_at_once():
    # k_i = 0.5, a_max = 0.03: |I| <= 0.06, so I = 0.02, 0.04, 0.06, 0.06, 0.06; then Δq = -0.02
    # takes it straight back to 0.04 (no stored excess to unwind).
    out = run_law(0.0, 0.5, [0.02] * 5 + [-0.02], a_max_q=0.03)
    np.testing.assert_allclose([i for i, _ in out], [0.02, 0.04, 0.06, 0.06, 0.06, 0.04], atol=1e-7)
    assert max(abs(a) for _, a in out) <= 0.03 + 1e-9
    # k_i = 0: no clamp, and the output is the P part alone
    out = run_law(0.3, 0.0, [0.02] * 4, a_max_q=0.03)
    np.testing.assert_allclose([i for i, _ in out], [0.02, 0.04, 0.06, 0.08], atol=1e-7)
    np.testing.assert_allclose([a for _, a in out], [-0.006] * 4, atol=1e-7)


def test_per_joint_gains():
    kp = np.arange(7) * 0.1
    integral, a = pi_law.pi_step(kp, 0.0, np.zeros(7), np.full(7, 0.01), AM[:7])
    np.testing.assert_allclose(np.asarray(a), -kp * 0.01, atol=1e-7)


def test_raw_action():
    u = np.asarray(pi_law.correction_to_u(np.zeros(7), AM))
    assert u.shape == (14,) and np.all(u == 0.5)  # zero error -> zero correction
    a = np.array([1.0, -1.0, 0.5, -0.5, 2.0, -3.0, 0.0]) * AM[:7]
    u = np.asarray(pi_law.correction_to_u(a, AM))
    np.testing.assert_allclose(u[:7], [1.0, 0.0, 0.75, 0.25, 1.0, 0.0, 0.5], atol=1e-6)  # beyond ±a_max: clipped
    assert np.all(u[7:] == 0.5)  # no velocity correction


@pytest.mark.parametrize("bad", [-0.1, np.nan, [0.1] * 6, "x"])
def test_gains_validated(bad):
    with pytest.raises(ValueError):
        pi_law.PICorrector(bad, 0.1)


def test_corrector_first_step_through_the_action_path():
    # Reference at rest at q0, reading 0.01 rad below on every joint, k_p = 0.5, k_i = 0.2:
    # Δq = -0.01, I = -0.01, a_q = 0.005 + 0.002 = 0.007; the 4 Hz filter starts from 0, so the
    # applied correction is α 0.007 with α = 0.672624 (mdp.filter_alpha), and q̇_f stays 0.
    q0 = bf.NEUTRAL_Q.astype(np.float64)
    q_ref, qd_ref = np.repeat(q0[None], 5, 0), np.zeros((5, 7))
    corr = pi_law.PICorrector(0.5, 0.2, CFG, record=True)
    corr.begin(q_ref, qd_ref)
    q_f, qd_f = corr.act(q0 - 0.01, np.zeros(7))
    alpha = mdp.filter_alpha(CFG)
    assert abs(alpha - 0.672624) < 1e-6
    np.testing.assert_allclose(q_f - q0, alpha * 0.007, atol=2e-6)
    np.testing.assert_allclose(qd_f, 0.0, atol=1e-7)
    rec = corr.records[0]
    np.testing.assert_allclose(rec["a_q"], 0.007, atol=1e-7)
    np.testing.assert_allclose(rec["integral"], -0.01, atol=1e-7)
    np.testing.assert_allclose(rec["integral_prev"], 0.0)
    np.testing.assert_allclose(rec["u"][:7], (0.007 / AM[:7] + 1) / 2, atol=1e-6)
    # the recorded state is the MDP's: its Δq slot is Δq / err_q_scale
    np.testing.assert_allclose(rec["obs"][mdp.OBS_SLICES["dp_o_t"]][:7], -0.01 / np.asarray(CFG.err_q_scale), rtol=1e-5)
    # second step, same reading: I = -0.02, a_q = 0.005 + 0.004 = 0.009
    corr.act(q0 - 0.01, np.zeros(7))
    np.testing.assert_allclose(corr.records[1]["a_q"], 0.009, atol=1e-7)


def test_static_sag_removed_on_the_real_robot():
    # Holding the neutral pose for 2 s at 0 kg the vendor controller leaves a steady sag
    # (about -0.9e-2 rad on S1, hidden seed 0); the PI law removes it.
    q_ref, qd_ref = np.repeat(bf.NEUTRAL_Q[None], 41, 0), np.zeros((41, 7))
    robot = rr.RealRobot(hidden_seed=0, payload_kg=0.0)
    base = ev.run_reference(robot, q_ref, qd_ref)
    pi = ev.run_reference(robot, q_ref, qd_ref, pi_law.PICorrector(0.2, 0.3))
    assert not base.aborted and not pi.aborted
    e_base = np.abs((base.q_obs - base.q_ref)[-10:].mean(0))
    e_pi = np.abs((pi.q_obs - pi.q_ref)[-10:].mean(0))
    assert e_base[1] > 5e-3  # the sag is there
    assert e_pi.sum() < 0.1 * e_base.sum()
    assert np.max(np.abs(pi.q_cmd - pi.q_ref)) <= AM[:7].max() + 1e-9  # within the action bound
