"""Forward kinematics against the URDF-derived table in docs/baxter_facts.md, the
geometric Jacobian against finite differences, so3_log against scipy, and the IK round trip."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from srcp_jax import baxter_facts as bf
from srcp_jax import kinematics as kin

TUCKED_Q = np.array([-1.0, -2.07, 3.0, 2.55, 0.0, 0.01, 0.0])  # docs/baxter_facts.md section 8

# docs/baxter_facts.md, section 8 (left_hand position, hand +z, gripper tip) and section 1 (axis origins).
FK_TABLE = [
    (bf.NEUTRAL_Q, (0.634, 0.829, 0.219), (0.078, 0.078, -0.994), (0.646, 0.841, 0.063)),
    (np.zeros(7), (0.798, 0.993, 0.321), (0.707, 0.707, 0.0), (0.909, 1.104, 0.321)),
    (bf.UNTUCKED_Q, (0.571, 0.181, 0.271), (0.054, 0.016, -0.998), (0.580, 0.183, 0.114)),
]
AXIS_ORIGINS_Q0 = np.array(
    [
        [0.0640, 0.2590, 0.1296],
        [0.1128, 0.3078, 0.4000],
        [0.1849, 0.3799, 0.4000],
        [0.3705, 0.5655, 0.3310],
        [0.4437, 0.6388, 0.3310],
        [0.6352, 0.8302, 0.3210],
        [0.7172, 0.9122, 0.3210],
        [0.7975, 0.9925, 0.3210],  # hand
    ]
)

fk_jit = jax.jit(kin.fk_frames)
jac_jit = jax.jit(kin.jacobian, static_argnums=1)


@pytest.mark.parametrize("q, p_hand, z_hand, p_tip", FK_TABLE)
def test_fk_named_poses(q, p_hand, z_hand, p_tip):
    p, rot = kin.hand_pose(jnp.asarray(q))
    np.testing.assert_allclose(p, p_hand, atol=1e-3)
    np.testing.assert_allclose(rot[:, 2], z_hand, atol=1e-3)
    np.testing.assert_allclose(kin.ee_point(jnp.asarray(q), bf.GRIPPER_TOOL_OFFSET), p_tip, atol=1.5e-3)
    np.testing.assert_allclose(kin.ee_point(jnp.asarray(q)), p, atol=1e-7)


def test_fk_tucked():
    p, _ = kin.hand_pose(jnp.asarray(TUCKED_Q))
    np.testing.assert_allclose(p, (-0.125, 0.357, 0.086), atol=1e-3)


def test_axis_origins_and_directions_at_zero():
    ps, rs = fk_jit(jnp.zeros(7))
    assert ps.shape == (kin.NUM_FRAMES, 3) and rs.shape == (kin.NUM_FRAMES, 3, 3)
    np.testing.assert_allclose(ps[1:], AXIS_ORIGINS_Q0, atol=6e-4)
    np.testing.assert_allclose(ps[0], bf.ARM_MOUNT_XYZ, atol=1e-6)
    axes = np.asarray(rs[kin.JOINT_FRAMES, :, 2])
    np.testing.assert_allclose(axes[0], (0, 0, 1), atol=1e-5)  # S0 points up
    s = np.sqrt(0.5)
    for j in (1, 3, 5):  # bend joints S1, E1, W1 parallel to (-0.707, 0.707, 0)
        assert abs(axes[j] @ np.array([-s, s, 0.0])) == pytest.approx(1.0, abs=1e-5)
    for j in (2, 4, 6):  # twist joints E0, W0, W2 parallel to (0.707, 0.707, 0)
        assert abs(axes[j] @ np.array([s, s, 0.0])) == pytest.approx(1.0, abs=1e-5)


def test_rotations_orthonormal_and_vmappable():
    rng = np.random.default_rng(0)
    qs = rng.uniform(bf.Q_LOWER, bf.Q_UPPER, size=(16, 7))
    ps, rs = jax.vmap(kin.fk_frames)(jnp.asarray(qs))
    assert ps.shape == (16, 9, 3) and rs.shape == (16, 9, 3, 3)
    eye = np.broadcast_to(np.eye(3), rs.shape)
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", rs, rs), eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(np.asarray(rs)), 1.0, atol=1e-5)
    p3, _ = kin.fk_frames(jnp.asarray(qs[3]))
    np.testing.assert_allclose(ps[3], p3, atol=1e-6)
    tips = jax.vmap(lambda q: kin.ee_point(q, bf.GRIPPER_TOOL_OFFSET))(jnp.asarray(qs))
    assert tips.shape == (16, 3)


def test_float64_path():
    with jax.enable_x64(True):
        p, rot = kin.hand_pose(jnp.asarray(bf.NEUTRAL_Q, dtype=jnp.float64))
        assert p.dtype == jnp.float64 and rot.dtype == jnp.float64
        np.testing.assert_allclose(p, (0.6339, 0.8289, 0.2194), atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("tool_offset", [0.0, bf.GRIPPER_TOOL_OFFSET])
def test_jacobian_matches_finite_differences(tool_offset):
    rng = np.random.default_rng(1)
    eps = 1e-6
    poses = jax.vmap(kin.tool_pose, in_axes=(0, None))
    with jax.enable_x64(True):
        for _ in range(3):
            q = rng.uniform(bf.Q_LOWER, bf.Q_UPPER)
            jac = np.asarray(kin.jacobian(jnp.asarray(q), tool_offset))
            steps = eps * np.eye(7)
            pp, rp = (np.asarray(a) for a in poses(jnp.asarray(q + steps), tool_offset))
            pm, rm = (np.asarray(a) for a in poses(jnp.asarray(q - steps), tool_offset))
            fd_lin = (pp - pm).T / (2 * eps)
            # world-frame angular velocity: log(R(q + e) R(q - e)^T) / 2e
            fd_ang = Rotation.from_matrix(rp @ np.swapaxes(rm, 1, 2)).as_rotvec().T / (2 * eps)
            np.testing.assert_allclose(jac, np.concatenate([fd_lin, fd_ang]), atol=1e-6)
    # The float32 path agrees with the float64 one.
    with jax.enable_x64(True):
        j64 = np.asarray(kin.jacobian(jnp.asarray(q), tool_offset))
    np.testing.assert_allclose(np.asarray(jac_jit(jnp.asarray(q, jnp.float32), tool_offset)), j64, atol=1e-5)


def test_so3_log_matches_scipy_including_near_pi():
    rng = np.random.default_rng(2)
    rotvecs = [Rotation.random(random_state=3).as_rotvec() for _ in range(1)]
    for angle in (0.0, 1e-5, 1e-3, 0.5, 2.0, 2.6, np.pi - 1e-3, np.pi - 1e-6):
        for _ in range(4):
            axis = rng.normal(size=3)
            rotvecs.append(axis / np.linalg.norm(axis) * angle)
    log = jax.jit(kin.so3_log)
    with jax.enable_x64(True):
        log64 = jax.jit(kin.so3_log)
        for w in rotvecs:
            rot = Rotation.from_rotvec(w).as_matrix()
            got = np.asarray(log64(jnp.asarray(rot)))
            angle = np.linalg.norm(w)
            if angle > np.pi - 1e-4:  # w and -w are the same rotation
                assert np.linalg.norm(got) == pytest.approx(angle, abs=1e-5)
                assert abs(abs(got @ w) / angle**2 - 1.0) < 1e-4
            else:
                np.testing.assert_allclose(got, w, atol=1e-7)
    for w in rotvecs:  # float32: coarser, still right
        got = np.asarray(log(jnp.asarray(Rotation.from_rotvec(w).as_matrix(), jnp.float32)))
        assert np.linalg.norm(got) == pytest.approx(np.linalg.norm(w), abs=2e-3)


IK_BATCH = 64


@pytest.fixture(scope="module")
def ik_batch():
    """Batched IK compiled once for this module: inputs are padded to IK_BATCH rows."""
    solve = jax.jit(jax.vmap(lambda p, r, q0: kin.ik(p, r, q0, tool_offset=bf.GRIPPER_TOOL_OFFSET, n_iters=80)))

    def call(p, r, q0):
        n = np.shape(p)[0]
        pad = lambda a: jnp.asarray(np.concatenate([np.asarray(a), np.repeat(np.asarray(a)[-1:], IK_BATCH - n, 0)]), jnp.float32)
        res = solve(pad(p), pad(r), pad(q0))
        return kin.IKResult(*(np.asarray(a)[:n] for a in res))

    return call


@pytest.mark.slow
def test_ik_round_trip(ik_batch):
    rng = np.random.default_rng(4)
    n = IK_BATCH
    margin = 0.05
    q_true = rng.uniform(bf.Q_LOWER + margin, bf.Q_UPPER - margin, size=(n, 7))
    p, r = jax.vmap(lambda q: kin.tool_pose(q, bf.GRIPPER_TOOL_OFFSET))(jnp.asarray(q_true, jnp.float32))
    seeds = q_true + rng.normal(0.0, 0.2, size=q_true.shape)
    res = ik_batch(p, r, jnp.asarray(seeds, jnp.float32))
    assert res.q.shape == (n, 7) and res.pos_err.shape == (n,) and res.rot_err.shape == (n,)
    pos_err, rot_err = np.asarray(res.pos_err), np.asarray(res.rot_err)
    assert np.all(pos_err < 1e-3), pos_err.max()
    assert np.all(rot_err < 5e-3), rot_err.max()
    # The reported errors are the true ones at the returned q.
    p2, r2 = jax.vmap(lambda q: kin.tool_pose(q, bf.GRIPPER_TOOL_OFFSET))(res.q)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(p2) - np.asarray(p), axis=1), pos_err, atol=2e-5)
    ang = np.linalg.norm(Rotation.from_matrix(np.asarray(r2) @ np.swapaxes(np.asarray(r), 1, 2)).as_rotvec(), axis=1)
    np.testing.assert_allclose(ang, rot_err, atol=5e-4)
    q = np.asarray(res.q)
    assert np.all(q >= bf.Q_LOWER + 0.02 - 1e-6) and np.all(q <= bf.Q_UPPER - 0.02 + 1e-6)


@pytest.mark.slow
def test_ik_unreachable_target_stays_finite_and_in_limits(ik_batch):
    p = jnp.asarray([[3.0, 3.0, 3.0], [0.6, 0.8, 0.2]], jnp.float32)
    r = jnp.asarray(np.stack([np.eye(3), np.eye(3)]), jnp.float32)
    seeds = jnp.asarray(np.stack([bf.NEUTRAL_Q, np.full(7, 10.0)]), jnp.float32)  # second seed outside limits
    res = ik_batch(p, r, seeds)
    q = np.asarray(res.q)
    assert np.all(np.isfinite(q))
    assert np.all(q >= bf.Q_LOWER + 0.02 - 1e-6) and np.all(q <= bf.Q_UPPER - 0.02 + 1e-6)
    assert float(res.pos_err[0]) > 1.0  # honest about failing


@pytest.mark.slow
def test_ik_seeded_from_neighbour_stays_close(ik_batch):
    """Continuity: a small pose change solved from the previous solution gives a small joint change."""
    q0 = jnp.asarray(bf.NEUTRAL_Q, jnp.float32)
    p0, r0 = kin.tool_pose(q0, bf.GRIPPER_TOOL_OFFSET)
    p1 = p0 + jnp.asarray([0.02, -0.01, 0.01], jnp.float32)
    res = ik_batch(p1[None], r0[None], q0[None])
    assert float(res.pos_err[0]) < 1e-3
    assert np.max(np.abs(np.asarray(res.q[0]) - bf.NEUTRAL_Q)) < 0.15
