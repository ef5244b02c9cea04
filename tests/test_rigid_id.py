"""The serial-chain RNE of the vendor feed-forward equals mujoco.mj_inverse on the nominal rigid model."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from srcp_jax import model as model_lib
from srcp_jax import rigid_id


@pytest.fixture(scope="module")
def nominal():
    m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams()))
    return m, rigid_id.SerialChain.from_model(m)


def _mj_inverse(m, q, qd, qdd):
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
    mujoco.mj_inverse(m, d)
    return d.qfrc_inverse.copy()


def test_chain_structure(nominal):
    m, ch = nominal
    assert ch.n == 7
    # the hand (no joint) is merged into the wrist link: total mass is conserved
    np.testing.assert_allclose(ch.mass.sum(), m.body_mass.sum(), rtol=1e-12)
    np.testing.assert_allclose(ch.mass[-1], m.body_mass[-2] + m.body_mass[-1], rtol=1e-12)


@pytest.mark.slow
def test_gravity_only_matches_mj_inverse_at_zero(nominal):
    m, ch = nominal
    z = np.zeros(7)
    with jax.enable_x64(True):
        tau = np.asarray(rigid_id.inverse(ch, jnp.asarray(z), jnp.asarray(z), jnp.asarray(z)))
    np.testing.assert_allclose(tau, _mj_inverse(m, z, z, z), atol=1e-10)


@pytest.mark.slow
def test_matches_mj_inverse_random_states(nominal):
    m, ch = nominal
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.uniform(-1, 1, (20, 7)) * s for s in (1.5, 2.0, 4.0))
    ref = np.stack([_mj_inverse(m, *x) for x in zip(q, qd, qdd)])
    with jax.enable_x64(True):
        f64 = np.asarray(jax.vmap(lambda a, b, c: rigid_id.inverse(ch, a, b, c))(q, qd, qdd))
    np.testing.assert_allclose(f64, ref, atol=1e-9)
    f32 = np.asarray(jax.jit(jax.vmap(lambda a, b, c: rigid_id.inverse(ch, a, b, c)))(
        *(jnp.asarray(x, jnp.float32) for x in (q, qd, qdd))))
    np.testing.assert_allclose(f32, ref, atol=1e-3 * np.abs(ref).max())


@pytest.mark.slow
def test_tilted_mount_and_no_gravity_match_mj_inverse():
    """A mount rotated about a horizontal axis (gravity then acts differently on the chain) and a
    model with gravity disabled: the base transform and the gravity flag are handled."""
    rng = np.random.default_rng(1)
    q, qd, qdd = (rng.uniform(-1, 1, (5, 7)) * s for s in (1.5, 2.0, 4.0))
    for tweak in ("tilt", "no_gravity"):
        m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams()))
        if tweak == "tilt":
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "left_arm_mount")
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, np.array([np.cos(0.3), np.sin(0.3), 0.0, 0.0]), m.body_quat[b].copy())
            m.body_quat[b] = quat
        else:
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
        ch = rigid_id.SerialChain.from_model(m)
        ref = np.stack([_mj_inverse(m, *x) for x in zip(q, qd, qdd)])
        with jax.enable_x64(True):
            got = np.asarray(jax.vmap(lambda a, b, c: rigid_id.inverse(ch, a, b, c))(q, qd, qdd))
        np.testing.assert_allclose(got, ref, atol=1e-9, err_msg=tweak)


def test_rejects_models_rne_does_not_cover():
    m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams()))
    m.dof_armature[2] = 0.1
    with pytest.raises(ValueError, match="dof_armature"):
        rigid_id.SerialChain.from_model(m)
    for field, value, match in (("body_gravcomp", 1.0, "gravcomp"), ("density", 1.2, "fluid")):
        m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams()))
        if field == "body_gravcomp":
            m.body_gravcomp[3] = value
        else:
            m.opt.density = value
        with pytest.raises(ValueError, match=match):
            rigid_id.SerialChain.from_model(m)
    m = model_lib.load_model_from_xml(model_lib.build_nominal_mjcf(model_lib.ArmParams()))
    if np.any(m.jnt_limited):
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        with pytest.raises(ValueError, match="joint limits"):
            rigid_id.SerialChain.from_model(m)
    flex = model_lib.load_model_from_xml(model_lib.build_mjcf(model_lib.ArmParams(), construction="rotor"))
    with pytest.raises(ValueError, match="SerialChain"):
        rigid_id.SerialChain.from_model(flex)
