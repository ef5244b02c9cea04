"""Inverse dynamics of a serial chain of hinge joints by recursive Newton-Euler, as two `lax.scan`s.

The vendor controller's feed-forward is the inverse dynamics of the NOMINAL RIGID arm, a serial
chain of 7 hinges with no armature, damping, springs, tendons or constraints
(`model.build_nominal_mjcf`). For such a model `mujoco.mj_inverse`'s qfrc_inverse is exactly
M(q) q̈ + c(q, q̇) + g(q), which this module computes with the textbook link-frame RNE
(Luh-Walker-Paul): a forward scan over the links for angular velocity / acceleration and the
frame-origin acceleration (gravity enters as a base acceleration of -g), a backward scan for the
forces and torques. Bodies welded to a link (no joint: the hand, the gripper) are merged into it
at build time (mass, centre of mass, inertia by the parallel-axis theorem), and bodies welded to
the world before the first joint (the arm mount) fold into the base transform.

Why not `mjx.inverse`: it runs MJX's generic pipeline (kinematics, com_pos, crb, factor_m,
tendons, passive, sensors) over the body tree, level by level, for every one of the 50 inner
steps of a control step; the chain's scan body is compiled once and is a few dozen small ops.
`tests/test_rigid_id.py` pins it to `mujoco.mj_inverse` (float64) at random states.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from srcp_jax.precision import full_precision


def _quat_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=float))
    return m.reshape(3, 3)


@dataclasses.dataclass(frozen=True)
class SerialChain:
    """Per-link constants (n links), all in float64 numpy; link i's frame is its body frame."""

    rot0: np.ndarray  # (n, 3, 3) fixed rotation parent frame <- link frame at q = 0
    pos: np.ndarray  # (n, 3) link origin in the parent frame
    axis: np.ndarray  # (n, 3) joint axis in the link frame (unit)
    mass: np.ndarray  # (n,)
    com: np.ndarray  # (n, 3) centre of mass in the link frame
    inertia: np.ndarray  # (n, 3, 3) about the centre of mass, link frame
    base_acc: np.ndarray  # (3,) -gravity in the world frame (link 0's parent frame, see rot0)

    @property
    def n(self) -> int:
        return int(self.mass.shape[0])

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "SerialChain":
        """The hinge chain of `m`; raises ValueError (naming the problem) if `m` is not one, or if it
        has dynamics RNE alone does not capture (armature, damping, springs, friction loss,
        tendons, equalities, contacts)."""
        bad = [name for name, v in (("dof_armature", m.dof_armature), ("dof_damping", m.dof_damping),
                                    ("jnt_stiffness", m.jnt_stiffness), ("dof_frictionloss", m.dof_frictionloss),
                                    ("jnt_pos", m.jnt_pos)) if np.any(np.asarray(v) != 0)]
        dsbl = int(m.opt.disableflags)
        no_constraint = bool(dsbl & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        if m.ntendon:
            bad.append("tendons")
        if m.neq:
            bad.append("equality constraints")
        if not (no_constraint or dsbl & mujoco.mjtDisableBit.mjDSBL_CONTACT) and (
                m.npair or (m.ngeom and np.any(m.geom_contype | m.geom_conaffinity))):
            bad.append("contacts")
        if not (no_constraint or dsbl & mujoco.mjtDisableBit.mjDSBL_LIMIT) and np.any(m.jnt_limited):
            bad.append("enabled joint limits")
        if np.any(np.asarray(m.body_gravcomp) != 0):
            bad.append("body_gravcomp")
        if m.opt.density != 0 or m.opt.viscosity != 0:
            bad.append("fluid density/viscosity")
        if bad:
            raise ValueError(f"SerialChain: the model has non-zero {', '.join(bad)}; RNE alone is not its inverse dynamics")
        if np.any(m.jnt_type != mujoco.mjtJoint.mjJNT_HINGE) or m.nq != m.njnt or m.nv != m.njnt:
            raise ValueError("SerialChain: every joint must be a hinge")
        jbody = [int(m.jnt_bodyid[j]) for j in range(m.njnt)]
        if len(set(jbody)) != m.njnt:
            raise ValueError("SerialChain: at most one joint per body")
        # ancestors of the first jointed body must be welded to the world; each jointed body's parent
        # is the previous jointed body or a welded descendant of it
        owner = {0: -1}  # body -> index of the link it is welded to (-1: the world)
        rel = {0: (np.eye(3), np.zeros(3))}  # body -> (R, p) in its owner's frame
        link_of_body = {b: i for i, b in enumerate(jbody)}
        for b in range(1, m.nbody):
            par = int(m.body_parentid[b])
            R_pb, p_pb = _quat_mat(m.body_quat[b]), np.asarray(m.body_pos[b], float)
            if b in link_of_body:
                i = link_of_body[b]
                if owner[par] != i - 1:
                    raise ValueError(f"SerialChain: body {m.body(b).name!r} is not the next link of a serial chain")
                owner[b], rel[b] = i, (np.eye(3), np.zeros(3))
            else:
                R_op, p_op = rel[par]
                owner[b], rel[b] = owner[par], (R_op @ R_pb, R_op @ p_pb + p_op)
        n = m.njnt
        rot0, pos = np.zeros((n, 3, 3)), np.zeros((n, 3))
        for i, b in enumerate(jbody):
            par = int(m.body_parentid[b])
            R_op, p_op = rel[par]
            rot0[i] = R_op @ _quat_mat(m.body_quat[b])
            pos[i] = R_op @ np.asarray(m.body_pos[b], float) + p_op
        mass, com, inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
        parts: list[list] = [[] for _ in range(n)]
        for b in range(1, m.nbody):
            if owner[b] < 0 or m.body_mass[b] == 0:
                continue
            R, p = rel[b]
            Ri = R @ _quat_mat(m.body_iquat[b])
            parts[owner[b]].append((float(m.body_mass[b]), R @ m.body_ipos[b] + p,
                                    Ri @ np.diag(m.body_inertia[b]) @ Ri.T))
        for i, ps in enumerate(parts):
            mass[i] = sum(mk for mk, _, _ in ps)
            if mass[i] == 0:
                continue
            com[i] = sum(mk * ck for mk, ck, _ in ps) / mass[i]
            for mk, ck, Ik in ps:
                d = ck - com[i]
                inertia[i] += Ik + mk * (d @ d * np.eye(3) - np.outer(d, d))
        # rot0[0] already holds the world-welded bodies' rotation, so link 0's parent frame is the world
        gravity = np.zeros(3) if dsbl & mujoco.mjtDisableBit.mjDSBL_GRAVITY else np.asarray(m.opt.gravity, float)
        base_acc = -gravity
        axis = np.asarray(m.jnt_axis, float) / np.linalg.norm(m.jnt_axis, axis=1, keepdims=True)
        return cls(rot0=rot0, pos=pos, axis=axis, mass=mass, com=com, inertia=inertia, base_acc=base_acc)


def _axis_rot(axis, angle):
    """Rodrigues: rotation by `angle` about unit `axis` (jnp)."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], dtype=angle.dtype)
    return jnp.eye(3, dtype=angle.dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


@full_precision  # no TF32 on GPUs (srcp_jax/precision.py)
def inverse(chain: SerialChain, q: jnp.ndarray, qd: jnp.ndarray, qdd: jnp.ndarray) -> jnp.ndarray:
    """Joint torques (n,) = M(q) qdd + c(q, qd) + g(q) for one state (q, qd, qdd each (n,)); vmap
    for batches. Same convention and value as `mujoco.mj_inverse`'s qfrc_inverse (test)."""
    dt = jnp.result_type(q)
    c = {k: jnp.asarray(getattr(chain, k), dt) for k in ("rot0", "pos", "axis", "mass", "com", "inertia")}

    def fwd(carry, x):
        w, dw, a = carry  # parent's angular velocity, angular acceleration, origin acceleration (parent frame)
        rot0, pos, axis, qi, qdi, qddi = x
        R = rot0 @ _axis_rot(axis, qi)  # parent <- link
        a = R.T @ (a + jnp.cross(dw, pos) + jnp.cross(w, jnp.cross(w, pos)))
        w_in = R.T @ w
        w = w_in + axis * qdi
        dw = R.T @ dw + axis * qddi + jnp.cross(w_in, axis * qdi)
        return (w, dw, a), (R, w, dw, a)

    z3 = jnp.zeros(3, dt)
    _, (R, w, dw, a) = jax.lax.scan(fwd, (z3, z3, jnp.asarray(chain.base_acc, dt)),
                                    (c["rot0"], c["pos"], c["axis"], q, qd, qdd))
    a_com = a + jnp.cross(dw, c["com"]) + jnp.cross(w, jnp.cross(w, c["com"]))
    F = c["mass"][:, None] * a_com
    Iw = jnp.einsum("nij,nj->ni", c["inertia"], w)
    N = jnp.einsum("nij,nj->ni", c["inertia"], dw) + jnp.cross(w, Iw)
    # child's rotation / position for link i is link i+1's (none for the last link)
    R_child = jnp.concatenate([R[1:], jnp.zeros((1, 3, 3), dt)])
    p_child = jnp.concatenate([c["pos"][1:], jnp.zeros((1, 3), dt)])

    def bwd(carry, x):
        f_c, n_c = carry  # child's force / torque in the child's frame
        Rc, pc, Fi, Ni, ci, axis = x
        f_p = Rc @ f_c
        f = f_p + Fi
        n = Ni + Rc @ n_c + jnp.cross(ci, Fi) + jnp.cross(pc, f_p)
        return (f, n), jnp.dot(n, axis)

    _, tau = jax.lax.scan(bwd, (z3, z3), (R_child, p_child, F, N, c["com"], c["axis"]), reverse=True)
    return tau
