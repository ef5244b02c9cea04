"""Pure-JAX kinematics of Baxter's left arm: forward kinematics, geometric Jacobian, batched IK.

The chain is the URDF one (docs/baxter_facts.md, section 1):

    base -> left_arm_mount -> s0 -> s1 -> e0 -> e1 -> w0 -> w1 -> w2 -> left_hand

Every revolute joint turns about its local +z axis. All numbers come from `srcp_jax.baxter_facts`;
the fixed transforms are converted once, at import, into numpy constants and cast to the dtype of
the joint vector at trace time, so every function works in float32 and in float64 (with
`jax_enable_x64`). Nothing here is batched: vmap the functions (`jax.vmap(fk_frames)(qs)`).

Frames returned by `fk_frames`, in chain order (see `FRAME_NAMES`):
    0      left_arm_mount
    1..7   the child-link frame of joint s0 .. w2 (origin on the joint axis, +z = joint axis)
    8      left_hand
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from srcp_jax import baxter_facts as bf
from srcp_jax.precision import full_precision

FRAME_NAMES = ("left_arm_mount",) + bf.JOINT_NAMES + ("left_hand",)
NUM_FRAMES = len(FRAME_NAMES)  # 9
HAND_FRAME = NUM_FRAMES - 1
JOINT_FRAMES = slice(1, 1 + bf.NUM_JOINTS)

# Fixed parts of the chain, numpy float64 (cast per call).
_MOUNT_P = np.asarray(bf.ARM_MOUNT_XYZ, dtype=np.float64)
_MOUNT_R = bf.rpy_to_matrix(bf.ARM_MOUNT_RPY)
_JOINT_P = np.asarray(bf.JOINT_XYZ, dtype=np.float64)  # (7, 3), in the parent link frame
_JOINT_R = np.stack([bf.rpy_to_matrix(rpy) for rpy in bf.JOINT_RPY])  # (7, 3, 3)
_HAND_P = np.asarray(bf.HAND_XYZ, dtype=np.float64)
_Q_LOWER = np.asarray(bf.Q_LOWER, dtype=np.float64)
_Q_UPPER = np.asarray(bf.Q_UPPER, dtype=np.float64)


def _float_dtype(x) -> jnp.dtype:
    dt = jnp.asarray(x).dtype
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.asarray(0.0).dtype


def _rot_z(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def fk_frames(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Positions (9, 3) and rotations (9, 3, 3) of all chain frames in the base frame.

    Order as `FRAME_NAMES`: arm mount, the 7 joint (child-link) frames, left_hand. Column 2 of a
    joint frame's rotation is that joint's axis in the base frame.
    """
    dt = _float_dtype(q)
    q = jnp.asarray(q, dt)
    p = jnp.asarray(_MOUNT_P, dt)
    rot = jnp.asarray(_MOUNT_R, dt)
    joint_p, joint_r = jnp.asarray(_JOINT_P, dt), jnp.asarray(_JOINT_R, dt)
    ps, rs = [p], [rot]
    for i in range(bf.NUM_JOINTS):  # 7 tiny unrolled steps; no loop carried under jit
        p = p + rot @ joint_p[i]
        rot = rot @ joint_r[i] @ _rot_z(q[i])
        ps.append(p)
        rs.append(rot)
    ps.append(p + rot @ jnp.asarray(_HAND_P, dt))
    rs.append(rot)
    return jnp.stack(ps), jnp.stack(rs)


def hand_pose(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Position (3,) and rotation (3, 3) of `left_hand` in the base frame."""
    ps, rs = fk_frames(q)
    return ps[HAND_FRAME], rs[HAND_FRAME]


def ee_point(q: jax.Array, tool_offset: float = 0.0) -> jax.Array:
    """Point at `tool_offset` metres along the hand's +z axis (0: left_hand;
    `baxter_facts.GRIPPER_TOOL_OFFSET`: the electric-gripper tip)."""
    p, rot = hand_pose(q)
    return p + tool_offset * rot[:, 2]


def tool_pose(q: jax.Array, tool_offset: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Position of the tool point and the (hand) rotation; the tool frame is the hand frame shifted along +z."""
    p, rot = hand_pose(q)
    return p + tool_offset * rot[:, 2], rot


def jacobian(q: jax.Array, tool_offset: float = 0.0) -> jax.Array:
    """Geometric Jacobian (6, 7) of the tool point: rows 0..2 linear velocity, 3..5 angular velocity,
    both in the base frame (spatial angular velocity, matching the world-frame `so3_log` error)."""
    ps, rs = fk_frames(q)
    p_tool = ps[HAND_FRAME] + tool_offset * rs[HAND_FRAME][:, 2]
    axes = rs[JOINT_FRAMES, :, 2]  # (7, 3)
    origins = ps[JOINT_FRAMES]  # (7, 3)
    lin = jnp.cross(axes, p_tool[None, :] - origins)  # (7, 3)
    return jnp.concatenate([lin.T, axes.T], axis=0)


def _safe_norm(v: jax.Array, eps: float) -> jax.Array:
    sq = jnp.sum(v * v, axis=-1)
    return jnp.sqrt(jnp.where(sq > eps * eps, sq, eps * eps))


def so3_log(rot: jax.Array) -> jax.Array:
    """Rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix; robust near 0 and pi."""
    dt = rot.dtype
    vee = jnp.stack([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])  # 2 sin(t) a
    half_tr = 0.5 * (jnp.trace(rot) - 1.0)  # cos(t)
    sin_t = 0.5 * jnp.sqrt(jnp.sum(vee * vee))
    theta = jnp.arctan2(sin_t, half_tr)
    # Regular branch: a * theta = vee * theta / (2 sin t); Taylor expansion near 0.
    small = theta < 1e-3
    sin_safe = jnp.where(small, 1.0, sin_t)
    factor = jnp.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * sin_safe))
    w_regular = factor * vee
    # Near pi, sin t is ill-conditioned: a a^T = (sym(R) - cos t I) / (1 - cos t).
    sym = 0.5 * (rot + rot.T)
    aat = (sym - half_tr * jnp.eye(3, dtype=dt)) / jnp.maximum(1.0 - half_tr, 1e-6)
    k = jnp.argmax(jnp.diagonal(aat))
    col = aat[:, k]
    axis = col / jnp.sqrt(jnp.maximum(aat[k, k], 1e-12))
    axis = jnp.where(jnp.dot(axis, vee) < 0.0, -axis, axis)
    w_pi = theta * axis
    return jnp.where(theta > 2.5, w_pi, w_regular)


def orientation_error(target_r: jax.Array, rot: jax.Array) -> jax.Array:
    """World-frame rotation vector taking `rot` to `target_r`: log(target_r @ rot^T)."""
    return so3_log(target_r @ rot.T)


class IKResult(NamedTuple):
    q: jax.Array  # (7,) joint solution (inside limits minus margin)
    pos_err: jax.Array  # () metres, tool-point position error
    rot_err: jax.Array  # () radians, orientation error angle


def _residual(q, target_p, target_r, tool_offset, rot_weight):
    ps, rs = fk_frames(q)
    rot = rs[HAND_FRAME]
    p_tool = ps[HAND_FRAME] + tool_offset * rot[:, 2]
    e_p = target_p - p_tool
    e_r = orientation_error(target_r, rot)
    axes = rs[JOINT_FRAMES, :, 2]
    lin = jnp.cross(axes, p_tool[None, :] - ps[JOINT_FRAMES])
    jac = jnp.concatenate([lin.T, rot_weight * axes.T], axis=0)
    err = jnp.concatenate([e_p, rot_weight * e_r])
    return err, jac


@full_precision  # no TF32 on GPUs (srcp_jax/precision.py)
def ik(
    target_p: jax.Array,
    target_r: jax.Array,
    q_init: jax.Array,
    *,
    tool_offset: float = 0.0,
    n_iters: int = 80,
    rot_weight: float = 0.5,
    damping: float = 1e-4,
    limit_margin: float = 0.02,
    max_step: float = 0.5,
) -> IKResult:
    """Damped-least-squares (Levenberg-Marquardt) IK for one 6D pose of the tool point.

    Minimises 0.5 |e|^2 with e = [p* - p(q); w (log(R* R(q)^T))], w = `rot_weight` metres per radian.
    Each of the fixed `n_iters` iterations (a `lax.fori_loop`) proposes
        dq = (J^T J + (0.5 |e|^2 + mu) I)^{-1} J^T e          (Sugihara's error-scaled damping)
    limits |dq| to `max_step`, clips q into [lower + margin, upper - margin] and keeps the step only
    if the cost falls (mu shrinks on success and grows on failure), so the result is never worse
    than the clipped seed. Random restarts are the caller's business: vmap over seeds and pick.
    `q_init` is clipped into the limits first; seed from the previous waypoint for continuity.
    Returns `IKResult(q, pos_err, rot_err)`; vmappable over targets and seeds.
    """
    dt = _float_dtype(q_init)
    target_p = jnp.asarray(target_p, dt)
    target_r = jnp.asarray(target_r, dt)
    lo = jnp.asarray(_Q_LOWER, dt) + limit_margin
    hi = jnp.asarray(_Q_UPPER, dt) - limit_margin
    q0 = jnp.clip(jnp.asarray(q_init, dt), lo, hi)
    eye = jnp.eye(bf.NUM_JOINTS, dtype=dt)

    def residual(q):
        return _residual(q, target_p, target_r, tool_offset, rot_weight)

    e0, j0 = residual(q0)

    def body(_, carry):
        q, err, jac, cost, mu = carry
        lhs = jac.T @ jac + (cost + mu) * eye
        dq = jnp.linalg.solve(lhs, jac.T @ err)
        norm = jnp.sqrt(jnp.sum(dq * dq))
        dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-12))
        q_new = jnp.clip(q + dq, lo, hi)
        err_new, jac_new = residual(q_new)
        cost_new = 0.5 * jnp.sum(err_new * err_new)
        accept = cost_new < cost
        q = jnp.where(accept, q_new, q)
        err = jnp.where(accept, err_new, err)
        jac = jnp.where(accept, jac_new, jac)
        cost = jnp.where(accept, cost_new, cost)
        mu = jnp.clip(jnp.where(accept, mu * 0.5, mu * 4.0), 1e-9, 1e3)
        return q, err, jac, cost, mu

    init = (q0, e0, j0, 0.5 * jnp.sum(e0 * e0), jnp.asarray(damping, dt))
    q, err, _, _, _ = jax.lax.fori_loop(0, n_iters, body, init)
    pos_err = jnp.sqrt(jnp.sum(err[:3] ** 2))
    rot_err = jnp.sqrt(jnp.sum(err[3:] ** 2)) / rot_weight
    return IKResult(q, pos_err, rot_err)
