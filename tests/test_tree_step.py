"""tree_step: the lean step's equations unrolled body by body (srcp_jax/envs/tree_step.py)."""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from conftest import mujoco_rollout
from srcp_jax import model as model_lib
from srcp_jax.envs import tree_step as ts

PENDULUM = """<mujoco><option timestep="0.01" integrator="Euler"><flag contact="disable" limit="disable"
 frictionloss="disable"/></option><worldbody><body><joint type="hinge" axis="0 1 0"/>
 <inertial pos="0.5 0 0" mass="2" diaginertia="0.01 0.01 0.01"/></body></worldbody>
 <actuator><motor joint="unnamed_joint_0" gear="1" ctrlrange="-3 3" ctrllimited="true"/></actuator></mujoco>"""


def _pendulum_xml():
    return PENDULUM.replace('joint="unnamed_joint_0"', 'joint="j"').replace('<joint type', '<joint name="j" type')


def _pendulum():
    return mujoco.MjModel.from_xml_string(_pendulum_xml())


def test_pendulum_step_by_hand():
    # a 2 kg point-like mass 0.5 m along +x from a hinge about +y, at rest: gravity's torque about +y
    # is l m g = 9.81 N m, M = m l^2 + I_yy = 0.51 kg m^2; ctrl 5 is clamped to the range's 3 N m
    m = _pendulum()
    step = ts.make_tree_step(m)
    mx = mjx.put_model(m)
    d = mjx.make_data(mx).replace(ctrl=jnp.array([5.0]))
    d1 = jax.jit(step)(mx, d)
    qacc = (9.81 + 3.0) / 0.51
    np.testing.assert_allclose(float(d1.qacc[0]), qacc, rtol=1e-5)
    np.testing.assert_allclose(float(d1.qvel[0]), 0.01 * qacc, rtol=1e-5)
    np.testing.assert_allclose(float(d1.qpos[0]), 0.01 * 0.01 * qacc, rtol=1e-5)  # semi-implicit Euler
    np.testing.assert_allclose(float(d1.time), 0.01, rtol=1e-6)
    # the same gravity torque as the generalised gravity force at rest: qfrc_bias = -l m g
    np.testing.assert_allclose(float(ts.make_gravity_bias(m)(mx, jnp.zeros(1))[0]), -9.81, rtol=1e-6)
    # hanging straight down (q = pi/2 rotates +x to -z about +y): no gravity torque
    d2 = jax.jit(step)(mx, mjx.make_data(mx).replace(qpos=jnp.array([np.pi / 2])))
    assert abs(float(d2.qacc[0])) < 1e-4


@pytest.fixture(scope="module")
def arm():
    m = model_lib.load_model_from_xml(model_lib.build_mjcf(model_lib.ArmParams(), construction="rotor"))
    return m, mjx.put_model(m)


@pytest.mark.slow
@pytest.mark.parametrize("x64", [False, True], ids=["float32", "float64"])
def test_tree_step_equals_mujoco_over_50_steps_with_randomised_fields(arm, x64):
    # the eight per-episode fields the MJX env randomises are read from the mjx.Model argument;
    # reference: MuJoCo C (float64) with the same fields set on a copy of the MjModel.
    # float64: the same equations, so rounding only (measured 2e-14 rad, 1e-12 rad/s); float32:
    # single-precision rounding through 50 steps of a stiff model (measured 8e-6 rad, 5e-4 rad/s)
    m, _ = arm
    with jax.enable_x64(x64):
        _compare_with_mujoco(m, x64)


def _compare_with_mujoco(m, x64):
    r = np.random.default_rng(1)
    mc = copy.deepcopy(m)
    mc.body_mass[:] *= r.uniform(0.9, 1.1, m.nbody)
    mc.body_inertia[:] *= r.uniform(0.9, 1.1, (m.nbody, 1))
    mc.tendon_stiffness[:] *= r.uniform(0.8, 1.2, m.ntendon)
    mc.tendon_damping[:] *= r.uniform(0.5, 2.0, m.ntendon)
    mc.dof_armature[:] *= r.uniform(0.7, 1.4, m.nv)
    mc.dof_damping[:] *= r.uniform(0.5, 2.0, m.nv)
    mc.jnt_stiffness[:] *= 1.1
    mc.qpos_spring[:] += 0.05
    mujoco.mj_setConst(mc, mujoco.MjData(mc))  # MuJoCo C caches armature in dof_M0 at compile time
    f32 = lambda a: jnp.asarray(a, jnp.float64 if x64 else jnp.float32)  # noqa: E731
    mx = mjx.put_model(m).replace(**{k: f32(getattr(mc, k)) for k in (
        "body_mass", "body_inertia", "tendon_stiffness", "tendon_damping", "dof_armature", "dof_damping",
        "jnt_stiffness", "qpos_spring")})
    qpos, qvel = r.uniform(-1, 1, m.nq), r.uniform(-2, 2, m.nv)
    ctrl, frc = r.uniform(-60, 60, m.nu), r.uniform(-1, 1, m.nv)  # beyond the +-50 / +-15 ctrl range
    d = mjx.make_data(mx).replace(qpos=f32(qpos), qvel=f32(qvel), ctrl=f32(ctrl), qfrc_applied=f32(frc))
    tree = ts.make_tree_step(m)
    b = jax.jit(lambda d: jax.lax.scan(lambda d, _: (tree(mx, d), None), d, None, length=50)[0])(d)
    dc = mujoco_rollout(mc, qpos, qvel, ctrl, frc, 50)
    assert np.abs(dc.qpos - qpos).max() > 1e-2  # the arm moved
    tol_q, tol_v = (1e-10, 1e-8) if x64 else (2e-5, 2e-3)
    assert b.qpos.dtype == (jnp.float64 if x64 else jnp.float32)
    np.testing.assert_allclose(np.asarray(b.qpos), dc.qpos, atol=tol_q)
    np.testing.assert_allclose(np.asarray(b.qvel), dc.qvel, atol=tol_v)
    np.testing.assert_allclose(float(b.time), dc.time, rtol=1e-6)


@pytest.mark.slow
def test_gravity_bias_equals_mujoco_at_rest(arm):
    # masses and inertias read from the mjx.Model: scaled in both models, not in the one the bias was built from
    m, mx = arm
    r = np.random.default_rng(2)
    mc = copy.deepcopy(m)
    mc.body_mass[:] *= r.uniform(0.7, 1.3, m.nbody)
    mc.body_inertia[:] *= r.uniform(0.7, 1.3, (m.nbody, 1))
    mx = mx.replace(body_mass=jnp.asarray(mc.body_mass, jnp.float32), body_inertia=jnp.asarray(mc.body_inertia, jnp.float32))
    bias = jax.jit(ts.make_gravity_bias(m))
    d = mujoco.MjData(mc)
    for _ in range(3):
        d.qpos[:] = r.uniform(-1.5, 1.5, m.nq)
        d.qvel[:] = 0.0
        mujoco.mj_forward(mc, d)
        np.testing.assert_allclose(np.asarray(bias(mx, jnp.asarray(d.qpos, jnp.float32))), d.qfrc_bias, atol=2e-5)
        assert np.abs(d.qfrc_bias).max() > 1.0  # the arm's gravity load is tens of N m


def test_check_tree_model_names_what_it_cannot_do(arm):
    m, _ = arm
    ts.check_tree_model(m)
    two = mujoco.MjModel.from_xml_string(
        '<mujoco><option integrator="Euler"><flag contact="disable" limit="disable" frictionloss="disable"/></option>'
        '<worldbody><body><joint axis="1 0 0"/><joint axis="0 1 0"/><geom size=".1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="more than one joint"):
        ts.check_tree_model(two)
    biased = mujoco.MjModel.from_xml_string(_pendulum_xml().replace('<motor joint="j" gear="1"',
                                                                    '<position joint="j" kp="10"'))
    with pytest.raises(ValueError, match="bias"):
        ts.check_tree_model(biased)
    damped = mujoco.MjModel.from_xml_string(_pendulum_xml().replace('<motor joint="j" gear="1"',
                                                                    '<motor joint="j" gear="1" damping="0.5"'))
    with pytest.raises(ValueError, match="actuator_damping is non-zero"):
        ts.check_tree_model(damped)
    poly = mujoco.MjModel.from_xml_string(_pendulum_xml().replace('<joint name="j"', '<joint name="j" stiffness="3 1 .5"'))
    with pytest.raises(ValueError, match="jnt_stiffnesspoly is non-zero"):
        ts.check_tree_model(poly)
