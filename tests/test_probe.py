"""The policy probe: feedback derivatives of the PI law (known gains) and of a random SAC agent
(against finite differences), bias pass-through, action statistics, the recording corrector."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from srcp_jax import baxter_facts as bf
from srcp_jax import evaluation as ev
from srcp_jax import mdp
from srcp_jax import pi_law
from srcp_jax import probe
from srcp_jax import real_robot as rr
from srcp_jax.agents import sac

CFG = mdp.MDPConfig()
KP = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
KI = 0.25


def synthetic_obs(n=4, dq=0.01, seed=0):
    """States with small random entries and a Δq slot of ±dq rad (scaled), far from any clip."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-0.3, 0.3, (n, mdp.OBS_SIZE)).astype(np.float32)
    obs[:, probe.DQ] = rng.choice([-dq, dq], (n, 7)) / np.asarray(CFG.err_q_scale)
    return obs


def test_pi_derivatives_are_its_gains():
    obs = synthetic_obs()
    aux = np.full((4, 7), 1e-3, np.float32)
    d = probe.feedback_derivatives(CFG, probe.pi_u_fn(KP, KI, CFG, "integral"), obs, aux)
    np.testing.assert_allclose(d["d_aq_d_dq"], np.broadcast_to(-KP, (4, 7)), atol=1e-5)  # I(t) held: -k_p
    np.testing.assert_allclose(d["d_aq_d_qo"], d["d_aq_d_dq"], atol=1e-6)  # the law does not read p_o(t)
    np.testing.assert_allclose(d["d_aq_d_aq_prev"], 0.0, atol=1e-7)  # nor a(t-1)
    off = d["cross"] * (1 - np.eye(7))
    np.testing.assert_allclose(off, 0.0, atol=1e-7)  # no coupling between joints
    d = probe.feedback_derivatives(CFG, probe.pi_u_fn(KP, KI, CFG, "previous"), obs, aux)
    np.testing.assert_allclose(d["d_aq_d_dq"], np.broadcast_to(-(KP + KI), (4, 7)), atol=1e-5)  # I(t-1) held


def test_pi_derivatives_follow_the_state_scaling():
    # Another Δq scaling (0.05 rad per state unit): the state is built by the MDP's own
    # `scale_error`, the probe converts back through it, so the gains are unchanged.
    cfg = mdp.MDPConfig(err_q_scale=(0.05,) * 7)
    dq = np.array([0.01, -0.02, 0.005, 0.0, 0.01, -0.01, 0.02])
    obs = np.zeros((1, mdp.OBS_SIZE), np.float32)
    obs[0, mdp.OBS_SLICES["dp_o_t"]] = np.asarray(mdp.scale_error(cfg, np.concatenate([dq, np.zeros(7)])))
    np.testing.assert_allclose(obs[0, probe.DQ], dq / 0.05, rtol=1e-6)
    d = probe.feedback_derivatives(cfg, probe.pi_u_fn(KP, KI, cfg, "integral"), obs, np.zeros((1, 7)))
    np.testing.assert_allclose(d["d_aq_d_dq"][0], -KP, atol=1e-5)


def test_pi_derivative_zero_where_saturated():
    obs = synthetic_obs(n=1)
    obs[:, probe.DQ] = 0.9  # Δq ≈ 0.9 err_q_scale: -k_p Δq - k_i I beyond -a_max once I is large
    aux = np.full((1, 7), -10.0, np.float32)  # k_i I = +2.5 rad >> a_max: u clipped at 1
    d = probe.feedback_derivatives(CFG, probe.pi_u_fn(KP, KI, CFG, "integral"), obs, aux)
    np.testing.assert_allclose(d["d_aq_d_dq"], 0.0, atol=1e-7)


@pytest.fixture(scope="module")
def agent():
    """A SAC agent with random (freshly initialised) parameters."""
    return sac.create_agent(jax.random.PRNGKey(1), sac.SACConfig())


def q_only(agent):
    """What the probe reads of an agent (cfg, actor_params) for a q-only (7-d) policy: the 14-d
    actor with its two heads cut to the q part, so its u is the 14-d policy's u[:7]."""
    params = dict(agent.actor_params)
    for head in ("head_first", "head_second"):
        params[head] = {"kernel": params[head]["kernel"][:, :7], "bias": params[head]["bias"][:7]}
    return types.SimpleNamespace(cfg=sac.SACConfig(action_size=7), actor_params=params)


@pytest.mark.parametrize("action_size", [14, 7])
def test_random_agent_derivatives_match_finite_differences(agent, action_size):
    ag = agent if action_size == 14 else q_only(agent)
    fns = probe.policy_u_fns(ag)
    obs = synthetic_obs(n=2, seed=action_size)
    d = probe.feedback_derivatives(CFG, fns["mean"], obs)
    assert d["d_aq_d_dq"].shape == (2, 7) and d["cross"].shape == (2, 7, 7)
    am, eq = np.asarray(mdp.a_max(CFG))[:7], np.asarray(CFG.err_q_scale)
    h = 1e-2  # in state units (Δq slot)
    u_fn = jax.jit(fns["mean"])
    for j in ((0, 3, 6) if action_size == 14 else (2,)):
        e = np.zeros(mdp.OBS_SIZE, np.float32)
        e[probe.DQ.start + j] = h
        up, dn = np.asarray(u_fn(obs[0] + e))[j], np.asarray(u_fn(obs[0] - e))[j]
        fd = 2 * am[j] * (up - dn) / (2 * h) / eq[j]  # a_q = (2u - 1) a_max, Δq = slot * err_q_scale
        np.testing.assert_allclose(d["d_aq_d_dq"][0, j], fd, rtol=2e-2, atol=1e-4)
    if action_size == 7:  # the q-only policy is the 14-d one's q part: the same derivatives
        d14 = probe.feedback_derivatives(CFG, probe.policy_u_fns(agent)["mean"], obs)
        np.testing.assert_allclose(d["d_aq_d_dq"], d14["d_aq_d_dq"], rtol=1e-5, atol=1e-7)
        return
    st = probe.policy_action_stats(ag, obs)
    assert len(st["entropy_nats_per_dim"]) == 14 and st["fraction_at_bound_sample"] is None
    dist = sac.apply_policy(ag.cfg, ag.actor_params, jnp.asarray(obs))
    ref = stats.beta(np.asarray(dist.alpha, np.float64), np.asarray(dist.beta, np.float64)).entropy().mean(0)
    np.testing.assert_allclose(st["entropy_nats_per_dim"], ref, atol=1e-3)
    mode, mean = np.asarray(dist.mode()), np.asarray(dist.mean())
    np.testing.assert_allclose(st["mode_mean_abs_diff"], np.abs(mode - mean).mean(0), atol=1e-7)


def test_pass_through_and_bound_fraction_by_hand():
    eb = np.array([[0.01, 0.02, 1e-4, 0, 0, 0, 0], [-0.01, 0.04, -1e-4, 0, 0, 0, 0]])
    ec = eb * np.array([0.5, 0.25, 1, 1, 1, 1, 1])
    pt = probe.pass_through(ec, eb)
    assert pt["fraction"][:2] == pytest.approx([0.5, 0.25])
    assert pt["fraction"][2:] == [None] * 5  # no bias to pass (RMS < 1e-3 rad)
    assert pt["all_joints"] == pytest.approx((0.5 * 2e-4 + 0.25 * 2e-3 + 2e-8) / (2e-4 + 2e-3 + 2e-8))
    u = np.array([[0.005, 0.5], [0.995, 0.5], [0.5, 0.011], [0.5, 0.98]])
    np.testing.assert_allclose(probe.at_bound(u), [0.5, 0.0])


def test_p_law_passes_one_over_one_plus_kp_of_a_static_sag():
    # The neutral pose held at 0.9 kg sags ~1.3e-2 rad (S1) and ~1.7e-2 rad (E1) under the vendor
    # controller. A P law (k_i = 0) on a plant with unit static gain leaves 1/(1 + k_p) of it;
    # a PI law removes it.
    q_ref, qd_ref = probe.hold_reference(bf.NEUTRAL_Q, 41)
    robot = rr.RealRobot(hidden_seed=0, payload_kg=0.9)
    (base,), _ = probe.run_cases(robot, [(q_ref, qd_ref)])
    (p_log,), (tr,) = probe.run_cases(robot, [(q_ref, qd_ref)], lambda: pi_law.PICorrector(0.5, 0.0, record=True))
    (pi_log,), _ = probe.run_cases(robot, [(q_ref, qd_ref)], lambda: pi_law.PICorrector(0.2, 0.3))
    e_b = probe.mean_signed_error(base, 10)[None]
    pt = probe.pass_through(probe.mean_signed_error(p_log, 10)[None], e_b)
    for j in (1, 3):
        assert pt["fraction"][j] == pytest.approx(1 / 1.5, abs=0.03)
    pi_pass = probe.pass_through(probe.mean_signed_error(pi_log, 10)[None], e_b)["fraction"][3]
    assert abs(pi_pass) < 0.25  # the integral has removed most of it within 2 s
    # the probe on the visited states of the P law returns -k_p; the u-function reproduces u sent
    d = probe.feedback_derivatives(CFG, probe.pi_u_fn(0.5, 0.0, CFG, "integral"), tr["obs"], tr["integral"])
    np.testing.assert_allclose(d["d_aq_d_dq"], -0.5, atol=1e-5)
    u = jax.vmap(probe.pi_u_fn(0.5, 0.0, CFG, "integral"))(tr["obs"], tr["integral"])
    np.testing.assert_allclose(np.asarray(u), tr["u"], atol=1e-6)


def test_recording_corrector_keeps_the_policy_states(agent):
    q_ref, qd_ref = probe.hold_reference(bf.NEUTRAL_Q, 8)
    corr = probe.RecordingCorrector(agent.actor_params, agent.cfg, CFG, deterministic=True)
    log = ev.run_reference(rr.RealRobot(hidden_seed=0), q_ref, qd_ref, corr)
    tr = corr.trace()
    assert tr["obs"].shape == (log.n_reached - 1, 112) and tr["u"].shape == (log.n_reached - 1, 14)
    u = np.asarray(jax.vmap(probe.policy_u_fns(agent)["mode"])(jnp.asarray(tr["obs"])))
    np.testing.assert_allclose(u, tr["u"], atol=1e-6)  # the u sent is the mode at the recorded state


def test_recording_corrector_q_only_policy(agent):
    if not hasattr(mdp, "action_dim"):
        pytest.skip("this MDP has no q-only (7-d) action option")
    cfg = mdp.MDPConfig(correct_velocity=False)
    ag = q_only(agent)
    q_ref, qd_ref = probe.hold_reference(bf.NEUTRAL_Q, 6)
    corr = probe.RecordingCorrector(ag.actor_params, ag.cfg, cfg, deterministic=True)
    ev.run_reference(rr.RealRobot(hidden_seed=0), q_ref, qd_ref, corr)
    tr = corr.trace()
    u = np.asarray(jax.vmap(probe.policy_u_fns(ag)["mode"])(jnp.asarray(tr["obs"])))
    assert u.shape == (5, 7)
    np.testing.assert_allclose(u, tr["u"][:, :7], atol=1e-6)  # the q part is the policy's u
    np.testing.assert_allclose(tr["u"][:, 7:], 0.5)  # no velocity correction


@pytest.mark.slow
def test_probe_script_reports_the_pi_gains(tmp_path):
    """experiments/probe_policy.py end to end on the PI law: with I(t) held, ∂a_q/∂Δq is -k_p."""
    import runpy
    from pathlib import Path

    mod = runpy.run_path(str(Path(__file__).resolve().parents[1] / "experiments" / "probe_policy.py"),
                         run_name="probe_policy")
    out = mod["main"](["--pi", "0.4", "0.3", "--n", "1", "--static-poses", "1", "--out", str(tmp_path)])
    fb = out["feedback"]["all"]
    np.testing.assert_allclose(fb["hold_integral"]["d_aq_d_dq"]["median"], -0.4, atol=1e-5)
    np.testing.assert_allclose(fb["hold_previous_integral"]["d_aq_d_dq"]["median"], -0.7, atol=1e-5)
    assert (tmp_path / "pi_kp0.4_ki0.3.json").exists() and set(out["tracking_validation"]) == {"0kg", "0.9kg"}
