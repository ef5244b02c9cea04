"""The MDP, agent and env options beyond the paper: defaults are the paper's, each option does what
its name says on numbers that can be checked by hand, and configs saved before they existed load."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import mdp
from srcp_jax.agents import sac


def test_paper_config_keeps_its_hash_and_old_dicts_load():
    cfg = mdp.MDPConfig()
    d = cfg.to_dict()
    assert not set(mdp.OPTION_FIELDS) & set(d)  # the options are not written at their defaults
    assert cfg.config_hash() == "545530d179dc"  # the paper configuration's hash before the options
    assert mdp.MDPConfig.from_dict(d) == cfg
    opt = dataclasses.replace(cfg, correct_velocity=False, err_scale_mult=2.0)
    assert mdp.MDPConfig.from_dict(opt.to_dict()) == opt
    assert opt.config_hash() != cfg.config_hash()
    with pytest.raises(ValueError, match="incompatible"):
        cfg.check_compatible(opt)


def test_position_only_action_is_expanded_with_zero_velocity_correction():
    cfg = mdp.MDPConfig(correct_velocity=False)
    assert mdp.action_dim(cfg) == 7 and mdp.action_dim(mdp.MDPConfig()) == 14
    u = jnp.ones(7)
    full = mdp.expand_action(cfg, u)
    np.testing.assert_array_equal(full, np.r_[np.ones(7), np.full(7, 0.5)])
    a = mdp.scale_action(cfg, u)
    np.testing.assert_allclose(a[:7], mdp.a_max(cfg)[:7])  # u = 1: the full positive bound
    np.testing.assert_array_equal(a[7:], 0.0)
    # a 14-d u given to a position-only MDP has its velocity part ignored
    np.testing.assert_array_equal(mdp.scale_action(cfg, jnp.ones(14))[7:], 0.0)
    carry = mdp.carry_init(cfg, jnp.zeros(7), jnp.zeros(7))
    _, q_f, qd_f, a_applied, _ = mdp.apply_action(cfg, carry, u, jnp.zeros(7), jnp.zeros(7))
    np.testing.assert_allclose(a_applied[:7], mdp.filter_alpha(cfg) * mdp.a_max(cfg)[:7], rtol=1e-6)
    np.testing.assert_array_equal(qd_f, 0.0)


def test_per_joint_bound_and_error_scale_factors():
    base = mdp.MDPConfig()
    cfg = mdp.MDPConfig(a_max_scale_q=(1, 1, 1, 1, 0.25, 0.25, 0.25), err_scale_mult=2.0)
    np.testing.assert_allclose(mdp.a_max(cfg)[:4], mdp.a_max(base)[:4])
    np.testing.assert_allclose(mdp.a_max(cfg)[4:7], 0.25 * mdp.a_max(base)[4:7])
    np.testing.assert_allclose(mdp.a_max(cfg)[7:], mdp.a_max(base)[7:])
    dp = 0.5 * jnp.concatenate([jnp.asarray(base.err_q_scale), jnp.asarray(base.err_v_scale)])
    np.testing.assert_allclose(mdp.scale_error(base, dp), 0.5, rtol=1e-6)
    np.testing.assert_allclose(mdp.scale_error(cfg, dp), 0.25, rtol=1e-6)  # twice the interval: half the value
    with pytest.raises(ValueError, match="err_scale_mult"):
        mdp.MDPConfig(err_scale_mult=0.0)
    with pytest.raises(ValueError, match="a_max_scale_q"):
        mdp.MDPConfig(a_max_scale_q=(1, 1, 1, 1, 1, 1, -1))


def test_residual_option_adds_a_pi_base_law_inside_the_bound():
    cfg = mdp.MDPConfig(base_kp=0.4, base_ki=0.3, correct_velocity=False)
    assert cfg.base_kp == (0.4,) * 7 and mdp.has_base_law(cfg) and not mdp.has_base_law(mdp.MDPConfig())
    alpha, am = mdp.filter_alpha(cfg), np.asarray(mdp.a_max(cfg))
    carry = mdp.carry_init(cfg, jnp.zeros(7), jnp.zeros(7))
    dq = jnp.full(7, 0.01)
    # u = 0.5 (no residual): I = 0.01, a_base = -0.4 * 0.01 - 0.3 * 0.01 = -0.007, y = α (-0.007)
    carry1, _, _, y, _ = mdp.apply_action(cfg, carry, jnp.full(7, 0.5), jnp.zeros(7), jnp.zeros(7), dq)
    np.testing.assert_allclose(carry1.integral, 0.01, rtol=1e-6)
    np.testing.assert_allclose(y[:7], alpha * -0.007, rtol=1e-5)
    # second step, same error: I = 0.02, a_base = -0.004 - 0.006 = -0.010; residual u = 0.75 adds a_max / 2
    _, _, _, y2, _ = mdp.apply_action(cfg, carry1, jnp.full(7, 0.75), jnp.zeros(7), jnp.zeros(7), dq)
    x2 = np.clip(-0.010 + 0.5 * am[:7], -am[:7], am[:7])
    np.testing.assert_allclose(y2[:7], y[:7] + alpha * (x2 - y[:7]), rtol=1e-5)
    # the sum keeps the bound: u = 0 with a large error saturates at -a_max
    _, _, _, y3, _ = mdp.apply_action(cfg, carry, jnp.zeros(7), jnp.zeros(7), jnp.zeros(7), jnp.full(7, 1.0))
    np.testing.assert_allclose(y3[:7], alpha * -am[:7], rtol=1e-5)
    # residual_scale shrinks the policy's part only
    half = mdp.MDPConfig(base_kp=0.4, base_ki=0.3, correct_velocity=False, residual_scale=0.5)
    _, _, _, y4, _ = mdp.apply_action(half, carry, jnp.ones(7), jnp.zeros(7), jnp.zeros(7), dq)
    np.testing.assert_allclose(y4[:7], alpha * (-0.007 + 0.5 * am[:7]), rtol=1e-5)
    with pytest.raises(ValueError, match="pass dq"):
        mdp.apply_action(cfg, carry, jnp.full(7, 0.5), jnp.zeros(7), jnp.zeros(7))
    with pytest.raises(ValueError, match="base_ki"):
        mdp.MDPConfig(base_ki=-0.1)
    assert mdp.MDPConfig.from_dict(cfg.to_dict()) == cfg


def test_residual_policy_at_zero_correction_is_the_pi_baseline():
    """With a raw action of 0.5 the residual option's action path commands, on a plant with a
    constant sag, exactly what the PI baseline's path commands."""
    from srcp_jax import pi_law

    kp, ki = 0.4, 0.3
    cfg = mdp.MDPConfig(base_kp=kp, base_ki=ki)
    paper = mdp.MDPConfig()
    T = 40
    q_ref = jnp.asarray(np.linspace(0, 0.2, T)[:, None] * np.ones((1, 7)), jnp.float32)
    qd_ref = jnp.zeros((T, 7), jnp.float32)
    carry_r, carry_p = mdp.carry_init(cfg, q_ref[0], qd_ref[0]), mdp.carry_init(paper, q_ref[0], qd_ref[0])
    integral = jnp.zeros(7)
    q_cmd = q_ref[0]
    am = mdp.a_max(paper)
    for t in range(T - 1):
        p_o = jnp.concatenate([q_cmd - 0.02, jnp.zeros(7)])  # the plant reads the command minus a sag
        p_r_t, p_r1, _ = mdp.reference_window(q_ref, qd_ref, jnp.int32(T), jnp.int32(t))
        carry_r, q_r_f, _, _, _ = mdp.apply_action(cfg, carry_r, jnp.full(14, 0.5), p_r1[:7], p_r1[7:],
                                                   p_o[:7] - p_r_t[:7])
        integral, a_q = pi_law.pi_step(kp, ki, integral, p_o[:7] - p_r_t[:7], am[:7])
        carry_p, q_p_f, _, _, _ = mdp.apply_action(paper, carry_p, pi_law.correction_to_u(a_q, am), p_r1[:7], p_r1[7:])
        np.testing.assert_allclose(q_r_f, q_p_f, atol=1e-6)
        q_cmd = q_r_f
    assert float(jnp.max(jnp.abs(carry_r.y[:7]))) > 0.01  # the integral built up a real correction
    with pytest.raises(ValueError, match="without a base law"):
        pi_law.make_pi_step(cfg)


def test_zero_actor_head_starts_at_no_correction():
    assert "actor_head_init" not in sac.SACConfig().to_dict()  # the paper's dict (and hash) is unchanged
    cfg = sac.SACConfig(action_size=7, beta_param_scale=300.0, actor_head_init="zeros")
    assert sac.SACConfig.from_dict(cfg.to_dict()) == cfg
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (5, 112), minval=-1.0, maxval=1.0)
    dist = sac.apply_policy(cfg, agent.actor_params, obs)
    np.testing.assert_array_equal(dist.mode(), 0.5)  # alpha = beta = 300 / 2 on every dimension
    np.testing.assert_allclose(dist.mean(), 0.5, rtol=1e-6)
    with pytest.raises(ValueError, match="actor_head_init"):
        sac.SACConfig(actor_head_init="ones")


def test_actor_delay_keeps_actor_and_temperature_while_the_critic_learns():
    from srcp_jax.agents.replay import Transition

    cfg = sac.SACConfig(action_size=7, actor_delay_updates=2)
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg)
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    batch = Transition(obs=jax.random.uniform(k[0], (8, 112)), action_u=jnp.full((8, 7), 0.3), reward=jnp.ones(8),
                       next_obs=jax.random.uniform(k[1], (8, 112)), terminal=jnp.zeros(8), truncated=jnp.zeros(8))
    same = lambda a, b: all(bool(jnp.all(x == y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    a1, _ = sac.update(agent, batch)
    a2, _ = sac.update(a1, batch)
    assert same(a2.actor_params, agent.actor_params) and float(a2.log_alpha) == float(agent.log_alpha)
    assert not same(a1.critic_params, agent.critic_params)  # the critic learns from the first update
    a3, _ = sac.update(a2, batch)  # update 3 (step 2 = the delay): the actor moves
    assert not same(a3.actor_params, agent.actor_params) and float(a3.log_alpha) != float(agent.log_alpha)
    assert "actor_delay_updates" not in sac.SACConfig().to_dict()
    with pytest.raises(ValueError, match="actor_delay_updates"):
        sac.SACConfig(actor_delay_updates=-1)


def test_action_rate_cost_charges_the_change_of_the_applied_correction():
    cfg = mdp.MDPConfig(action_rate_cost=2.0)
    am = mdp.a_max(cfg)
    z = jnp.zeros(7)
    a_now = jnp.concatenate([0.5 * am[:7], jnp.zeros(7)])  # half the bound on every q dimension
    r0, _ = mdp.reward(mdp.MDPConfig(), z, z, z, z)
    r1, _ = mdp.reward(cfg, z, z, z, z, a_now, jnp.zeros(14))
    np.testing.assert_allclose(r0 - r1, 2.0 * 0.5 * 7 / 14, rtol=1e-6)  # mean over the 14 dims
    r2, _ = mdp.reward(cfg, z, z, z, z, a_now, a_now)
    np.testing.assert_allclose(r2, r0, rtol=1e-6)  # a constant correction costs nothing
    # post_physics charges a(t) against the a(t-1) its history holds
    hist = mdp.History(p_o=jnp.zeros((3, 14)), a=jnp.stack([jnp.zeros(14), a_now]))
    q_ref = jnp.zeros((10, 7))
    info = {"clipped_q": jnp.zeros(7, bool), "clipped_v": jnp.zeros(7, bool)}
    out = [mdp.post_physics(c, hist, jnp.int32(0), q_ref, q_ref, jnp.int32(10), z, z, z, jnp.bool_(True), z,
                            jnp.zeros(14), info, 1.0)[2] for c in (mdp.MDPConfig(), cfg)]
    np.testing.assert_allclose(out[0] - out[1], 2.0 * 0.5 * 7 / 14, rtol=1e-6)
    with pytest.raises(ValueError, match="a_before"):
        mdp.reward(cfg, z, z, z, z, a_now)
    assert "action_rate_cost" not in mdp.MDPConfig().to_dict()


@pytest.mark.slow
def test_policy_step_of_a_position_only_agent():
    from srcp_jax import policy

    mcfg = mdp.MDPConfig(correct_velocity=False)
    scfg = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    agent = sac.create_agent(jax.random.PRNGKey(0), scfg)
    step = policy.make_policy_step(scfg, mcfg, True)
    q_ref = jnp.zeros((128, 7))
    p_o = np.zeros(14, np.float32)
    hist = mdp.history_init(jnp.asarray(p_o))
    carry = mdp.carry_init(mcfg, q_ref[0], q_ref[0])
    _, _, a, packed = step(agent.actor_params, hist, carry, jnp.zeros(14), p_o, np.bool_(True), q_ref, q_ref,
                           jnp.int32(100), np.int32(0), jax.random.PRNGKey(1))
    out = policy.unpack(np.asarray(packed))
    np.testing.assert_array_equal(out["u"][7:], 0.5)
    np.testing.assert_array_equal(np.asarray(a)[7:], 0.0)
    with pytest.raises(ValueError, match="7-d action"):
        policy.make_policy_step(sac.SACConfig(), mcfg, True)


def test_randomization_config_checks_and_round_trip():
    from srcp_jax.envs.mjx_env import RandomizationConfig

    r = RandomizationConfig(enabled=True, payload_kg=(0, 1.5), disturbance_torque=(0.5, 6, 3.5, 4, 1.3, 1.3, 0.2))
    assert RandomizationConfig.from_dict(r.to_dict()) == r
    with pytest.raises(ValueError, match="payload_kg"):
        RandomizationConfig(payload_kg=(1.0, 0.5))
    with pytest.raises(ValueError, match="disturbance_torque"):
        RandomizationConfig(disturbance_torque=(1.0,) * 6)
    with pytest.raises(ValueError, match="unknown RandomizationConfig fields"):
        RandomizationConfig.from_dict({"payload": 1.0})


@pytest.mark.slow
def test_random_payload_slot_matches_a_fixed_payload_and_disturbance_reaches_link_dofs():
    """Without stepping the physics: the payload slot at 0.9 kg gives the gravity load of the arm
    built with a 0.9 kg payload, the nominal parameters hold it at 0 kg, and the disturbance
    torques land on the link dofs of qfrc_applied."""
    from srcp_jax import model as model_lib
    from srcp_jax.envs.mjx_env import MJXEnv, RandomizationConfig

    q = np.zeros((1, 20, 7), np.float32)
    qd = np.zeros_like(q)
    L = np.array([20])
    fixed = MJXEnv(q, qd, L, params=model_lib.ArmParams().replace(payload_mass=0.9))
    empty = MJXEnv(q, qd, L)
    dr = RandomizationConfig(enabled=True, payload_kg=(0.9, 0.9), disturbance_torque=(1, 2, 3, 4, 5, 6, 7))
    slot = MJXEnv(q, qd, L, randomization=dr)
    q0 = jnp.asarray([0.3, -0.5, 0.2, 1.0, -0.4, 0.8, 0.1])

    def load(env, phys):
        m = env._model(phys)
        qpos = jnp.zeros(env.m_cpu.nq).at[env.link_qpos].set(q0).at[env.motor_qpos].set(q0)
        return np.asarray(env._gravity(m, qpos)[env.link_dof])

    phys = slot.randomize(jax.random.PRNGKey(3))
    assert float(phys.body_mass[slot.payload_body]) == pytest.approx(0.9)
    # link masses are randomised too: compare with the same masses on the fixed-payload model
    arm = slot.arm_bodies
    fixed_phys = fixed.nominal_phys().replace(body_mass=fixed.nominal_phys().body_mass.at[arm].set(phys.body_mass[arm]),
                                              body_inertia=fixed.nominal_phys().body_inertia.at[arm].set(
                                                  phys.body_inertia[arm]))
    np.testing.assert_allclose(load(slot, phys), load(fixed, fixed_phys), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(load(slot, slot.nominal_phys()), load(empty, empty.nominal_phys()), rtol=1e-4, atol=1e-4)
    d = np.asarray(phys.disturbance)
    assert np.all(np.abs(d) <= np.arange(1, 8)) and np.any(d != 0)
    fr = np.arange(100, 107, dtype=np.float32)
    qfrc = np.concatenate([fr, d, [0.0]])[slot._frc_src]
    np.testing.assert_array_equal(qfrc[slot.idx.link_dof], d)
    np.testing.assert_array_equal(qfrc[slot.idx.motor_dof], fr)


def test_pretrain_overrides_reach_every_config():
    from srcp_jax.cli import apply_pretrain_overrides as apply_overrides

    from srcp_jax.envs.mjx_env import RandomizationConfig
    from srcp_jax.training.pretrain import PretrainConfig

    s, p, m, e, applied = apply_overrides(
        sac.SACConfig(), PretrainConfig(),
        ["mdp.correct_velocity=false", "env.payload_kg=0,1.5", "sac.beta_param_scale=300", "batch_size=64"],
        mdp.MDPConfig(), RandomizationConfig())
    assert (m.correct_velocity, e.payload_kg, s.beta_param_scale, p.batch_size) == (False, (0.0, 1.5), 300.0, 64)
    assert set(applied) == {"mdp.correct_velocity", "env.payload_kg", "sac.beta_param_scale", "pretrain.batch_size"}
    with pytest.raises(ValueError, match="valid keys: pretrain"):
        apply_overrides(sac.SACConfig(), PretrainConfig(), ["foo=1"], mdp.MDPConfig(), RandomizationConfig())
    with pytest.raises(ValueError, match="PretrainConfig's"):
        apply_overrides(sac.SACConfig(), PretrainConfig(), ["sac.batch_size=64"], mdp.MDPConfig(), RandomizationConfig())


def test_fine_tuning_keeps_the_checkpoints_objective(monkeypatch):
    """A pretrained temperature fits the target entropy it was trained against: init from a
    checkpoint keeps the checkpoint's objective fields unless the user sets them, and takes the
    other fields (the LR schedule) from the fine-tuning config."""
    from srcp_jax import policy as policy_lib
    from srcp_jax.training import online

    pre_cfg = sac.SACConfig(action_size=7, target_entropy_concentration=50.0, discount=0.9, beta_param_scale=300.0)
    pre = sac.create_agent(jax.random.PRNGKey(0), pre_cfg)
    monkeypatch.setattr(policy_lib, "load_agent_any", lambda path, seed_index=0: (pre, mdp.MDPConfig()))
    ft = sac.SACConfig(action_size=7, lr_max=5e-4)  # paper objective: c = 5, discount 0.85
    agent, _, info = online.init_agent("checkpoint", ft, 0, "ckpt")
    assert agent.cfg.target_entropy_concentration == 50.0 and agent.cfg.discount == 0.9
    assert agent.cfg.beta_param_scale == 300.0 and agent.cfg.lr_max == 5e-4
    assert info["objective_from_checkpoint"]["target_entropy_concentration"] == 50.0
    agent, _, info = online.init_agent("checkpoint", ft, 0, "ckpt", explicit={"target_entropy_concentration"})
    assert agent.cfg.target_entropy_concentration == 5.0 and agent.cfg.discount == 0.9
    assert "target_entropy_concentration" not in info["objective_from_checkpoint"]


def test_fine_tuning_takes_a_temperature_the_user_sets(monkeypatch):
    """The checkpoint's temperature is carried, unless sac.init_temperature is given: then that."""
    from srcp_jax import policy as policy_lib
    from srcp_jax.training import online

    pre = sac.create_agent(jax.random.PRNGKey(0), sac.SACConfig(action_size=7, init_temperature=0.2))
    monkeypatch.setattr(policy_lib, "load_agent_any", lambda path, seed_index=0: (pre, mdp.MDPConfig()))
    ft = sac.SACConfig(action_size=7, init_temperature=0.01)
    agent, _, info = online.init_agent("checkpoint", ft, 0, "ckpt")
    assert float(agent.alpha) == pytest.approx(0.2) and info["alpha"] == pytest.approx(0.2)
    agent, _, info = online.init_agent("checkpoint", ft, 0, "ckpt", explicit={"init_temperature"})
    assert float(agent.alpha) == pytest.approx(0.01) and info["pretrained_alpha"] == pytest.approx(0.2)


def test_random_payload_robot_hangs_a_new_mass_before_each_episode():
    from srcp_jax.robots import RandomPayloadRobot

    built = []

    class Arm:  # records the payload it was built with
        dt = 0.05

        def __init__(self, kg):
            self.kg = kg

        def reset(self, q0):
            return ("reset", self.kg)

        def step(self, q_f, qd_f):
            return ("step", self.kg)

        def safe_stop(self):
            pass

    def make(kg, k):
        built.append((round(kg, 6), k))
        return Arm(kg)

    r = RandomPayloadRobot(make, 0.0, 1.5, seed=3)
    assert r.dt == 0.05 and built == [(0.0, -1)]
    outs = [r.reset(np.zeros(7)) for _ in range(3)]
    assert r.step(None, None) == ("step", r.payloads[-1])
    expect = [float(np.random.default_rng([3, k]).uniform(0.0, 1.5)) for k in range(3)]
    assert r.payloads == pytest.approx(expect) and [o[1] for o in outs] == pytest.approx(expect)
    assert len(set(r.payloads)) == 3 and all(0.0 <= x <= 1.5 for x in r.payloads)
    assert RandomPayloadRobot(make, 0.0, 1.5, seed=3).payloads == []  # the stream restarts per instance
    with pytest.raises(ValueError, match="payload range"):
        RandomPayloadRobot(make, 1.0, 0.5)


def test_actor_prior_weight_adds_the_pull_of_the_beta_mean_toward_half():
    cfg0 = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    cfg = sac.SACConfig(action_size=7, beta_param_scale=300.0, actor_prior_weight=2.0)
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg0)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 112))
    key = jax.random.PRNGKey(2)
    l0, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg0)
    l1, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg)
    m = sac.apply_policy(cfg0, agent.actor_params, obs).mean()
    assert float(l1 - l0) == pytest.approx(2.0 * float(jnp.mean(jnp.sum((m - 0.5) ** 2, axis=-1))), rel=1e-4)
    # a zero actor head has mean exactly 0.5: the pull adds nothing
    z = sac.create_agent(jax.random.PRNGKey(0), sac.SACConfig(action_size=7, actor_head_init="zeros"))
    lz0, _ = sac.actor_loss(z.actor_params, z.critic_params, 0.1, obs, key, cfg0)
    lz1, _ = sac.actor_loss(z.actor_params, z.critic_params, 0.1, obs, key, cfg)
    assert float(lz1) == float(lz0)
    assert "actor_prior_weight" not in sac.SACConfig().to_dict()
    with pytest.raises(ValueError, match="actor_prior_weight"):
        sac.SACConfig(actor_prior_weight=-1.0)


def test_actor_bc_weight_adds_the_pull_of_the_beta_mean_toward_the_batch_action():
    cfg0 = sac.SACConfig(action_size=7, actor_head_init="zeros")
    cfg = dataclasses.replace(cfg0, actor_bc_weight=3.0)
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg0)
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 112))
    key = jax.random.PRNGKey(2)
    # a zero head's mean is 0.5 everywhere: a batch action of 0.7 on every dimension costs
    # 3 * 7 * 0.2^2 = 0.84 per row
    action = jnp.full((4, 7), 0.7)
    l0, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg0, action)
    l1, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg, action)
    assert float(l1 - l0) == pytest.approx(0.84, rel=1e-5)
    with pytest.raises(ValueError, match="batch's action"):
        sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg)
    # the update passes the replay batch's action: a step of the pulled actor moves its mean toward it
    batch = sac.Transition(obs=obs, action_u=action, reward=jnp.zeros(4), next_obs=obs, terminal=jnp.zeros(4),
                           truncated=jnp.zeros(4))
    pulled = sac.create_agent(jax.random.PRNGKey(0), dataclasses.replace(cfg, actor_bc_weight=1e4))
    after, _ = sac.update(pulled, batch)
    m = sac.apply_policy(cfg, after.actor_params, obs).mean()
    assert float(jnp.min(m)) > 0.5
    assert "actor_bc_weight" not in sac.SACConfig().to_dict()
    with pytest.raises(ValueError, match="actor_bc_weight"):
        sac.SACConfig(actor_bc_weight=-1.0)


def test_actor_bc_target_init_pulls_toward_the_anchor_actors_mean():
    cfg0 = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg0)
    anchor = sac.create_agent(jax.random.PRNGKey(1), sac.SACConfig(action_size=7, actor_head_init="zeros"))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 112))
    key = jax.random.PRNGKey(2)
    # a zero-head anchor's mean is 0.5 everywhere: the pull toward it is the pull toward half
    init = dataclasses.replace(cfg0, actor_bc_weight=2.0, actor_bc_target="init")
    half = dataclasses.replace(cfg0, actor_prior_weight=2.0)
    l_init, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, init, None, anchor.actor_params)
    l_half, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, half)
    assert float(l_init) == pytest.approx(float(l_half), rel=1e-6)
    # an anchor equal to the actor adds nothing
    l_self, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, init, None, agent.actor_params)
    l0, _ = sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, cfg0)
    assert float(l_self) == pytest.approx(float(l0), rel=1e-6)
    with pytest.raises(ValueError, match="anchor actor"):
        sac.actor_loss(agent.actor_params, agent.critic_params, 0.1, obs, key, init, jnp.zeros((4, 7)))
    with pytest.raises(ValueError, match="actor_bc_target"):
        sac.SACConfig(actor_bc_target="clone")
    assert "actor_bc_target" not in sac.SACConfig().to_dict()


def test_explore_concentration_scale_keeps_the_mean_and_shrinks_the_spread():
    base = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    agent = sac.create_agent(jax.random.PRNGKey(0), base)
    obs = jnp.tile(jax.random.uniform(jax.random.PRNGKey(1), (1, 112)), (4000, 1))
    m = sac.apply_policy(base, agent.actor_params, obs[:1]).mean()[0]
    keys = jax.random.PRNGKey(3)
    u1 = sac.act(agent.actor_params, obs, keys, cfg=base)
    u100 = sac.act(agent.actor_params, obs, keys, cfg=dataclasses.replace(base, explore_concentration_scale=100.0))
    # Beta(k a, k b) has the mean a / (a + b) and, for large a + b, about 1/k of the variance
    assert np.allclose(np.mean(u100, axis=0), m, atol=2e-3)
    ratio = np.var(u100, axis=0) / np.var(u1, axis=0)
    assert np.all((ratio > 0.005) & (ratio < 0.02))
    # the mode and the SAC losses are the policy's own
    assert np.array_equal(sac.act(agent.actor_params, obs[:2], keys, True, cfg=base),
                          sac.act(agent.actor_params, obs[:2], keys, True,
                                  cfg=dataclasses.replace(base, explore_concentration_scale=100.0)))
    assert "explore_concentration_scale" not in sac.SACConfig().to_dict()
    with pytest.raises(ValueError, match="explore_concentration_scale"):
        sac.SACConfig(explore_concentration_scale=0.0)


def test_pretraining_refuses_the_init_anchor_in_one_line():
    from srcp_jax import cli
    from srcp_jax.training.pretrain import PretrainConfig

    with pytest.raises(ValueError, match="actor_bc_target=init: the anchor is an online run's first actor"):
        cli.apply_pretrain_overrides(sac.SACConfig(), PretrainConfig(),
                                     ["sac.actor_bc_weight=1", "sac.actor_bc_target=init"])
    s, _, _ = cli.apply_pretrain_overrides(sac.SACConfig(), PretrainConfig(), ["sac.actor_bc_weight=1"])
    assert s.actor_bc_target == "replay" and s.actor_bc_weight == 1.0
