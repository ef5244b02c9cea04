"""MJCF builder (srcp_jax.model): kinematics against the URDF chain, the nominal rigid model, the
SEA constructions, the committed XML files, the collision checker and input errors."""

from __future__ import annotations

import filecmp
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import kinematics as kin
from srcp_jax import model as M

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MJCF_DIR = os.path.join(REPO, "baxter_mjcf")
# left_hand at the neutral pose: forward kinematics of the URDF chain (docs/baxter_facts.md, section 1).
NEUTRAL_HAND = np.array([0.634, 0.829, 0.219])
G = 9.81


def _model(kind: str) -> mujoco.MjModel:
    xml = {"nominal": M.build_nominal_mjcf(), "rotor": M.build_mjcf(),
           "serial": M.build_mjcf(construction="serial")}[kind]
    return M.load_model_from_xml(xml, kind)


@pytest.fixture(scope="module")
def models():
    return {k: _model(k) for k in ("nominal", "rotor", "serial")}


def _set_link_angles(m, q, motor_offset=None):
    """qpos with the link angles q; for the flexible models the motors sit at q + motor_offset
    (rotor: motor hinge; serial: link = motor + deflection, so deflection = -motor_offset)."""
    idx = M.arm_index(m)
    qpos = np.zeros(m.nq)
    off = np.zeros(7) if motor_offset is None else motor_offset
    if idx.serial:
        qpos[idx.motor_qpos] = q + off
        qpos[idx.link_qpos] = -off
    else:
        qpos[idx.link_qpos] = q
        if idx.motor_qpos.size:
            qpos[idx.motor_qpos] = q + off
    return qpos, idx


def _hand(m, qpos, idx):
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    return d.site_xpos[idx.hand_site].copy(), d.site_xmat[idx.hand_site].reshape(3, 3).copy()


def _fk64(q):
    with jax.enable_x64(True):
        p, r = kin.hand_pose(jnp.asarray(q, jnp.float64))
        return np.asarray(p), np.asarray(r)


# ------------------------------------------------------------------ kinematics


@pytest.mark.parametrize("kind", ["nominal", "rotor", "serial"])
def test_neutral_hand_position(models, kind):
    m = models[kind]
    qpos, idx = _set_link_angles(m, bf.NEUTRAL_Q)
    p, _ = _hand(m, qpos, idx)
    np.testing.assert_allclose(p, NEUTRAL_HAND, atol=2e-3)


@pytest.mark.parametrize("kind", ["nominal", "rotor", "serial"])
def test_mjcf_fk_equals_urdf_chain(models, kind):
    """MuJoCo's left_hand site equals the pure-JAX URDF chain for random joint angles, and the
    motor-side angles (rotor construction) / spring deflections (serial: link = motor + deflection)
    enter exactly as the construction says."""
    m = models[kind]
    rng = np.random.default_rng(7)
    for _ in range(6):
        q = rng.uniform(bf.Q_LOWER, bf.Q_UPPER)
        off = rng.normal(0.0, 0.05, 7) if kind != "nominal" else None
        qpos, idx = _set_link_angles(m, q, off)
        np.testing.assert_allclose(idx.link_q(qpos), q, atol=1e-12)
        p, r = _hand(m, qpos, idx)
        p_ref, r_ref = _fk64(q)
        np.testing.assert_allclose(p, p_ref, atol=1e-6)
        np.testing.assert_allclose(r, r_ref, atol=1e-6)


def test_serial_link_angle_is_motor_plus_deflection(models):
    m = models["serial"]
    idx = M.arm_index(m)
    assert idx.serial
    rng = np.random.default_rng(3)
    q_motor, defl = rng.uniform(-1, 1, 7), rng.normal(0, 0.05, 7)
    qpos = np.zeros(m.nq)
    qpos[idx.motor_qpos], qpos[idx.link_qpos] = q_motor, defl
    np.testing.assert_allclose(idx.link_q(qpos), q_motor + defl)
    qvel = np.zeros(m.nv)
    qvel[idx.motor_dof], qvel[idx.link_dof] = 0.3, -0.1
    np.testing.assert_allclose(idx.link_qd(qvel), np.full(7, 0.2))
    p, _ = _hand(m, qpos, idx)
    np.testing.assert_allclose(p, _fk64(q_motor + defl)[0], atol=1e-6)


# ------------------------------------------------------------------ nominal rigid model


def test_nominal_model_is_rigid_urdf(models):
    m = models["nominal"]
    assert (m.nq, m.nv, m.nu) == (7, 7, 7)
    assert m.ntendon == 0
    np.testing.assert_array_equal(m.dof_armature, 0.0)
    np.testing.assert_array_equal(m.dof_damping, 0.0)
    np.testing.assert_array_equal(m.jnt_stiffness, 0.0)
    np.testing.assert_array_equal(m.dof_frictionloss, 0.0)
    arm = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in list(bf.LINK_NAMES) + ["left_hand"]]
    assert min(arm) > 0
    assert m.body_mass[arm].sum() == pytest.approx(19.71, abs=5e-3)  # URDF: 5.70 + 3.23 + ... + 0.19
    assert m.body_mass.sum() == pytest.approx(m.body_mass[arm].sum())  # nothing else has mass
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], bf.EFFORT_LIMIT)


def test_nominal_gravity_torques_at_zero(models):
    """Arm straight out (q = 0): S1 carries ~52.9 Nm, E1 ~15.6 Nm. Cross-checked by statics:
    tau_j = sum_i ((c_i - o_j) x m_i g) . a_j over the bodies outboard of joint j."""
    m = models["nominal"]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert abs(d.qfrc_bias[1]) == pytest.approx(52.9, abs=0.05)
    assert abs(d.qfrc_bias[3]) == pytest.approx(15.6, abs=0.05)
    for j, jn in ((1, "left_s1"), (3, "left_e1")):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)
        o, a = d.xanchor[jid], d.xaxis[jid]
        first = m.jnt_bodyid[jid]
        bodies = [b for b in range(m.nbody) if b >= first]  # the chain is serial: outboard = later ids
        tau_g = sum(np.dot(np.cross(d.xipos[b] - o, m.body_mass[b] * np.array([0, 0, -G])), a) for b in bodies)
        assert d.qfrc_bias[j] == pytest.approx(-tau_g, rel=1e-9)  # bias = -(gravity generalised force)


# ------------------------------------------------------------------ flexible constructions


def test_flexible_rotor_structure(models):
    m = models["rotor"]
    idx = M.arm_index(m)
    p = M.ArmParams()
    assert (m.nq, m.nv, m.nu, m.ntendon) == (14, 14, 7, 7)
    assert not idx.serial
    np.testing.assert_allclose(m.tendon_stiffness, bf.SEA_STIFFNESS)
    np.testing.assert_allclose(m.tendon_damping, p.sea_damping)
    np.testing.assert_allclose(m.dof_armature[idx.motor_dof], p.rotor_inertia)
    np.testing.assert_allclose(m.dof_damping[idx.motor_dof], p.motor_viscous)
    np.testing.assert_array_equal(m.dof_armature[idx.link_dof], 0.0)
    # the S1 gravity-assist spring sits on the S1 link hinge only
    stiff = m.jnt_stiffness[[m.dof_jntid[i] for i in idx.link_dof]]
    np.testing.assert_allclose(stiff, [0, p.s1_spring_stiffness, 0, 0, 0, 0, 0])
    assert m.qpos_spring[idx.link_qpos[1]] == pytest.approx(p.s1_spring_ref)
    # actuators drive the motor hinges
    np.testing.assert_array_equal(m.actuator_trnid[idx.actuator, 0], [m.dof_jntid[i] for i in idx.motor_dof])


def _depth(m, body):
    n = 0
    while body:
        body, n = m.body_parentid[body], n + 1
    return n


def test_flexible_serial_structure(models):
    rotor, serial = models["rotor"], models["serial"]
    idx = M.arm_index(serial)
    assert (serial.nq, serial.nv, serial.nu) == (14, 14, 7)
    stiff = serial.jnt_stiffness[[serial.dof_jntid[i] for i in idx.link_dof]]
    np.testing.assert_allclose(stiff, bf.SEA_STIFFNESS)  # deflection hinges carry the SEA springs
    assert serial.ntendon == 1  # the S1 assist spring, on motor + deflection = link angle
    hand = [mujoco.mj_name2id(x, mujoco.mjtObj.mjOBJ_BODY, "left_hand") for x in (rotor, serial)]
    assert _depth(serial, hand[1]) == _depth(rotor, hand[0]) + 7


def test_flexible_model_mass_and_payload():
    base = _model("rotor").body_mass.sum()
    assert base == pytest.approx(19.71 + 7e-4, abs=5e-3)  # + seven 0.1 g rotor leaves
    heavy = M.load_model_from_xml(M.build_mjcf(M.ArmParams(payload_mass=0.9))).body_mass.sum()
    assert heavy - base == pytest.approx(0.9, abs=1e-9)
    # the nominal (vendor) model never carries the payload
    assert M.load_model_from_xml(M.build_nominal_mjcf(M.ArmParams(payload_mass=0.9))).body_mass.sum() == \
        pytest.approx(19.71082, abs=1e-6)


# ------------------------------------------------------------------ committed files


def test_committed_mjcf_files_match_builder(tmp_path):
    paths = M.write_mjcf_files(str(tmp_path))
    names = sorted(os.path.basename(p) for p in paths)
    assert names == sorted(f for f in os.listdir(MJCF_DIR) if f.endswith(".xml"))
    for p in paths:
        committed = os.path.join(MJCF_DIR, os.path.basename(p))
        assert filecmp.cmp(p, committed, shallow=False), (
            f"{committed} differs from the builder's output; regenerate with `python -m srcp_jax.model`")
        m = M.load_mjcf_file(committed)  # and each one loads with the Baxter joints
        assert m.njnt >= 7


# ------------------------------------------------------------------ collision checker


@pytest.fixture(scope="module")
def collides():
    return M.make_collision_checker()


def test_collision_free_poses(collides):
    assert not collides(bf.NEUTRAL_Q)[0]
    assert not collides(bf.UNTUCKED_Q)[0]
    assert not collides(np.zeros(7))[0]


def test_colliding_poses(collides):
    table = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # straight arm lowered 1 rad: hand at z -0.46
    assert _fk64(table)[0][2] < M.TABLE_TOP_Z
    folded = np.array([0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 0.0])  # lowered, elbow folded back into the torso
    s0_limit = np.array([bf.Q_LOWER[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # shoulder swung into the torso
    out = collides(np.stack([bf.NEUTRAL_Q, table, folded, s0_limit]))
    assert out.shape == (4,) and out.dtype == bool
    np.testing.assert_array_equal(out, [False, True, True, True])


def test_collision_checker_shape_error(collides):
    with pytest.raises(ValueError, match=r"\(T, 7\)"):
        collides(np.zeros((3, 6)))


# ------------------------------------------------------------------ parameters and input errors


def test_arm_params_validation():
    with pytest.raises(ValueError, match="payload"):
        M.ArmParams(payload_mass=-0.1)
    with pytest.raises(ValueError, match="payload"):
        M.ArmParams(payload_mass=float("nan"))
    with pytest.raises(ValueError, match="sea_stiffness"):
        M.ArmParams(sea_stiffness=(843.0,) * 6)
    with pytest.raises(ValueError, match="rotor_inertia"):
        M.ArmParams(rotor_inertia=(0.0,) * 7)
    with pytest.raises(ValueError, match="link_mass_scale"):
        M.ArmParams(link_mass_scale=(1.0,) * 7)
    with pytest.raises(ValueError, match="timestep"):
        M.ArmParams(timestep=0.01)
    with pytest.raises(ValueError, match="unknown ArmParams fields"):
        M.ArmParams.from_dict({"bogus": 1})


def test_arm_params_round_trip_and_hash():
    p = M.ArmParams(payload_mass=0.9).replace(sea_stiffness=[800.0] * 7)  # replace() coerces lists
    assert p.sea_stiffness == (800.0,) * 7
    q = M.ArmParams.from_dict(p.to_dict())
    assert q == p and q.config_hash() == p.config_hash()
    assert M.ArmParams().config_hash() != p.config_hash()


def test_unknown_construction():
    with pytest.raises(ValueError, match="construction"):
        M.build_mjcf(construction="parallel")


def test_malformed_mjcf_names_source():
    with pytest.raises(ValueError, match="malformed MJCF in my_arm.xml"):
        M.load_model_from_xml("<mujoco><worldbody><body></worldbody>", source="my_arm.xml")


def test_missing_and_malformed_files(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        M.load_mjcf_file(str(missing))
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody>")
    with pytest.raises(ValueError, match="broken.xml"):
        M.load_mjcf_file(str(bad))


def test_mjcf_without_baxter_joints(tmp_path):
    f = tmp_path / "pendulum.xml"
    f.write_text('<mujoco><worldbody><body><joint name="hinge" axis="0 1 0"/>'
                 '<geom type="sphere" size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match=r"pendulum.xml lacks the Baxter joints.*left_s0"):
        M.load_mjcf_file(str(f))
    with pytest.raises(KeyError, match="left_s0"):
        M.arm_index(M.load_model_from_xml(f.read_text()))


def test_joint_index():
    assert bf.joint_index("left_s1") == 1 and bf.joint_index("w2") == 6
    with pytest.raises(KeyError, match="unknown joint name 'left_x9'"):
        bf.joint_index("left_x9")
