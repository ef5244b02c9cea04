"""A fused physics step for hinge-joint trees: `lean_step`'s equations written out body by body.

`lean_step` calls MJX's stage functions (kinematics, com_pos, tendon, crb, com_vel, passive, rne,
actuation), each a handful of batched array kernels over bodies or dofs, plus scans over the
tree's depth. For a small fixed tree like the arm (17 bodies, 14 hinge dofs, 7 fixed tendons, 7
joint motors) the same physics is a few thousand scalar multiply-adds per env, so `tree_step`
unrolls it in Python at trace time into one graph of elementwise operations on scalars: under
`vmap` every operation is an elementwise op over the batch, which XLA fuses into a few loops
(CPU) or kernels (GPU), with no gathers, small matmuls or scans. Constants of the model
(geometry, axes, tendon coefficients, actuator gains) are folded in: products with an exact 0
or 1 are never emitted.

Equations (MuJoCo's, with the spatial quantities taken about the world origin instead of the
root's subtree centre of mass; the same numbers up to rounding):

    kinematics   R_b = R_parent Q_b Rot(axis, q - qpos0),  x_b about the joint anchor;
    inertia      composite rigid body about the origin (mass, first and second moments);
    M            M_ij = S_j' I^c_body(i) S_i for j an ancestor-or-self dof of i, + armature;
    bias         recursive Newton-Euler at zero acceleration with the base accelerating at -g;
    passive      joint springs, dof damping, fixed-tendon spring-dampers (deadband lengthspring);
    actuation    fixed gain, no bias, joint transmission, ctrl clamped to ctrlrange;
    Euler        qacc = (M + dt diag(damping))^-1 (passive - bias + actuator + applied),
                 qvel += dt qacc, qpos += dt qvel (`lean_step.tree_solve`).

What the step reads from its `mjx.Model` argument: the eight fields the MJX env randomises per
episode (body_mass, body_inertia, tendon_stiffness, tendon_damping, dof_armature, dof_damping,
jnt_stiffness, qpos_spring). Everything else (geometry, axes, tendon coefficients and spring
lengths, actuator gains and ranges, gravity, timestep) is taken from the `MjModel` given to
`make_tree_step` and baked into the graph. From `mjx.Data` it reads qpos, qvel, ctrl and
qfrc_applied (not xfrc_applied) and writes qpos, qvel, qacc and time; the other fields are left as
they were (no kinematics, inertia or force fields are maintained). `check_tree_model` refuses,
naming them, the model features it knows the step leaves out (on top of
`lean_step.check_lean_model`): more than one joint per body, non-joint tendons or transmissions,
non-fixed gains, actuator bias, force limits, actuator damping or armature, the polynomial
spring/damper terms, disabled actuator groups, mocap bodies, gravity compensation, fluid forces.
"""

from __future__ import annotations

from typing import Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from srcp_jax.envs import lean_step

Num = Union[float, jax.Array]
_EPS = 1e-12  # constants this close to 0 or +-1 are folded to exactly 0 or +-1


# --------------------------------------------------------------- scalar algebra with constant folding
def _c(x) -> float:
    x = float(x)
    for v in (0.0, 1.0, -1.0):
        if abs(x - v) < _EPS:
            return v
    return x


def _const(x) -> bool:
    return isinstance(x, float)


def add(a: Num, b: Num) -> Num:
    if _const(a) and a == 0.0:
        return b
    if _const(b) and b == 0.0:
        return a
    return a + b


def sub(a: Num, b: Num) -> Num:
    if _const(b) and b == 0.0:
        return a
    if _const(a) and a == 0.0:
        return -b
    return a - b


def mul(a: Num, b: Num) -> Num:
    if _const(b) and not _const(a):
        a, b = b, a
    if _const(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
        if _const(b) and b == 0.0:
            return 0.0
    return a * b


def sum_(*xs: Num) -> Num:
    out = 0.0
    for x in xs:
        out = add(out, x)
    return out


def dot3(u, v) -> Num:
    return sum_(mul(u[0], v[0]), mul(u[1], v[1]), mul(u[2], v[2]))


def cross(u, v) -> tuple:
    return (sub(mul(u[1], v[2]), mul(u[2], v[1])),
            sub(mul(u[2], v[0]), mul(u[0], v[2])),
            sub(mul(u[0], v[1]), mul(u[1], v[0])))


def vadd(u, v) -> tuple:
    return tuple(add(a, b) for a, b in zip(u, v))


def vsub(u, v) -> tuple:
    return tuple(sub(a, b) for a, b in zip(u, v))


def vscale(s: Num, u) -> tuple:
    return tuple(mul(s, a) for a in u)


def matvec(R, v) -> tuple:
    return tuple(dot3(R[i], v) for i in range(3))


def matmul(A, B) -> tuple:
    return tuple(tuple(sum_(*(mul(A[i][k], B[k][j]) for k in range(3))) for j in range(3)) for i in range(3))


def _const_mat(R: np.ndarray) -> tuple:
    return tuple(tuple(_c(R[i, j]) for j in range(3)) for i in range(3))


def _quat2mat(q: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, np.float64))
    return R.reshape(3, 3)


def _axis_rotation(axis, c: Num, s: Num) -> tuple:
    """Rot(axis, angle) = I + s K + (1 - c) K^2 (K = [axis]x, constant), folded."""
    a = np.asarray(axis, np.float64)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    K2 = K @ K
    omc = sub(1.0, c)
    return tuple(tuple(sum_(1.0 if i == j else 0.0, mul(_c(K[i, j]), s), mul(_c(K2[i, j]), omc))
                       for j in range(3)) for i in range(3))


# --------------------------------------------------------------- spatial algebra (angular first)
def cross_motion(v, u) -> tuple:
    """(w, v) x_m (w2, v2) = (w x w2, w x v2 + v x w2)."""
    w, lin = v[:3], v[3:]
    w2, lin2 = u[:3], u[3:]
    return cross(w, w2) + vadd(cross(w, lin2), cross(lin, w2))


def cross_force(v, f) -> tuple:
    """(w, v) x_f (n, f) = (w x n + v x f, w x f)."""
    w, lin = v[:3], v[3:]
    n, fl = f[:3], f[3:]
    return vadd(cross(w, n), cross(lin, fl)) + cross(w, fl)


def inertia_mul(I, u) -> tuple:
    """Spatial inertia (m, h = m c, J about the origin: xx, yy, zz, xy, xz, yz) times motion."""
    m, h, J = I
    w, lin = u[:3], u[3:]
    Jw = (sum_(mul(J[0], w[0]), mul(J[3], w[1]), mul(J[4], w[2])),
          sum_(mul(J[3], w[0]), mul(J[1], w[1]), mul(J[5], w[2])),
          sum_(mul(J[4], w[0]), mul(J[5], w[1]), mul(J[2], w[2])))
    return vadd(Jw, cross(h, lin)) + vsub(vscale(m, lin), cross(h, w))


def inertia_add(A, B) -> tuple:
    return (add(A[0], B[0]), vadd(A[1], B[1]), tuple(add(a, b) for a, b in zip(A[2], B[2])))


def sdot(u, f) -> Num:
    return sum_(*(mul(a, b) for a, b in zip(u, f)))


# --------------------------------------------------------------- model check
def check_tree_model(m: mujoco.MjModel) -> None:
    """Raise ValueError naming every feature of `m` that `tree_step` would get wrong (after
    `lean_step.check_lean_model`, which raises first for the features it covers)."""
    lean_step.check_lean_model(m)
    problems = _hinge_tree_problems(m)
    if m.ntendon and np.any(m.wrap_type != mujoco.mjtWrap.mjWRAP_JOINT):
        problems.append("a tendon is not a fixed (joint) tendon")
    if m.nu:
        if np.any(m.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT):
            problems.append("an actuator has a non-joint transmission")
        if np.any(m.actuator_gaintype != mujoco.mjtGain.mjGAIN_FIXED):
            problems.append("an actuator gain is not fixed")
        if np.any(m.actuator_biastype != mujoco.mjtBias.mjBIAS_NONE):
            problems.append("an actuator has a bias")
        if np.any(m.actuator_forcelimited):
            problems.append("an actuator is force-limited")
    if np.any(m.jnt_actfrclimited):
        problems.append("a joint has an actuator force limit")
    if np.any(m.body_gravcomp != 0):
        problems.append("gravity compensation is non-zero")
    if m.opt.density != 0 or m.opt.viscosity != 0:
        problems.append("fluid forces are enabled (density/viscosity)")
    # MuJoCo 4 fields the step does not model (absent in older versions: skipped there)
    for field in ("jnt_stiffnesspoly", "dof_dampingpoly", "tendon_stiffnesspoly", "tendon_dampingpoly",
                  "actuator_damping", "actuator_dampingpoly", "actuator_armature"):
        v = getattr(m, field, None)
        if v is not None and np.size(v) and np.any(np.asarray(v) != 0):
            problems.append(f"{field} is non-zero")
    if getattr(m.opt, "disableactuator", 0):
        problems.append("actuator groups are disabled (opt.disableactuator)")
    if m.nmocap:
        problems.append(f"nmocap = {m.nmocap} (must be 0)")
    if problems:
        raise ValueError("tree_step does not support this model: " + "; ".join(problems))


# --------------------------------------------------------------- the step
def _hinge_tree_problems(m: mujoco.MjModel) -> list:
    problems = []
    if np.any(m.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        problems.append("a joint is not a hinge")
    if np.any(np.bincount(m.jnt_bodyid, minlength=m.nbody) > 1):
        problems.append("a body has more than one joint")
    return problems


def _check_hinge_tree(m: mujoco.MjModel) -> None:
    problems = _hinge_tree_problems(m)
    if problems:
        raise ValueError("tree_step does not support this model: " + "; ".join(problems))


def _tree_parts(m: mujoco.MjModel):
    """(kinematics(mx, q) -> (S, Ib), rne(S, Ib, qd) -> qfrc_bias list) for a hinge-only tree:
    S the world-frame motion axis of each dof, Ib each body's spatial inertia about the origin."""
    _check_hinge_tree(m)
    nb, nv = m.nbody, m.nv
    gravity = np.zeros(3) if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY else np.asarray(m.opt.gravity)
    parent = [int(p) for p in m.body_parentid]
    body_jnt = {int(b): j for j, b in enumerate(m.jnt_bodyid)}
    body_pos = [tuple(_c(x) for x in m.body_pos[b]) for b in range(nb)]
    body_Q = [_const_mat(_quat2mat(m.body_quat[b])) for b in range(nb)]
    ipos = [tuple(_c(x) for x in m.body_ipos[b]) for b in range(nb)]
    iQ = [_const_mat(_quat2mat(m.body_iquat[b])) for b in range(nb)]
    dof_body = [int(b) for b in m.dof_bodyid]

    def kinematics(mx: mjx.Model, q: list):
        mass, inertia = mx.body_mass, mx.body_inertia
        # kinematics, spatial inertia about the origin, motion subspace S of each dof
        R = [None] * nb
        x = [None] * nb
        S = [None] * nv
        Ib = [None] * nb
        R[0] = _const_mat(np.eye(3))
        x[0] = (0.0, 0.0, 0.0)
        for b in range(1, nb):
            p = parent[b]
            xb = vadd(x[p], matvec(R[p], body_pos[b]))
            Rb = matmul(R[p], body_Q[b])
            if b in body_jnt:
                j = body_jnt[b]
                jp = tuple(_c(v) for v in m.jnt_pos[j])
                anchor = vadd(xb, matvec(Rb, jp))
                axis_local = tuple(_c(v) for v in m.jnt_axis[j])
                axis = matvec(Rb, axis_local)
                ang = sub(q[m.jnt_qposadr[j]], _c(m.qpos0[m.jnt_qposadr[j]]))
                Rb = matmul(Rb, _axis_rotation(m.jnt_axis[j], jnp.cos(ang), jnp.sin(ang)))
                xb = vsub(anchor, matvec(Rb, jp))
                S[m.jnt_dofadr[j]] = axis + cross(anchor, axis)  # (a, a x (0 - anchor))
            R[b], x[b] = Rb, xb
            mb = mass[b]
            c = vadd(xb, matvec(Rb, ipos[b]))
            Ri = matmul(Rb, iQ[b])
            Id = (inertia[b, 0], inertia[b, 1], inertia[b, 2])
            Ic = {(k, l): sum_(*(mul(mul(Ri[k][n], Ri[l][n]), Id[n]) for n in range(3)))
                  for k, l in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))}
            cc = dot3(c, c)
            J = (add(Ic[0, 0], mul(mb, sub(cc, mul(c[0], c[0])))),
                 add(Ic[1, 1], mul(mb, sub(cc, mul(c[1], c[1])))),
                 add(Ic[2, 2], mul(mb, sub(cc, mul(c[2], c[2])))),
                 sub(Ic[0, 1], mul(mb, mul(c[0], c[1]))),
                 sub(Ic[0, 2], mul(mb, mul(c[0], c[2]))),
                 sub(Ic[1, 2], mul(mb, mul(c[1], c[2]))))
            Ib[b] = (mb, vscale(mb, c), J)
        return S, Ib

    def rne(S: list, Ib: list, qd: list) -> list:
        """qfrc_bias (Coriolis, centrifugal and gravity forces) at zero joint acceleration; pass
        qd = [0.0] * nv (constants) for the gravity load alone: every velocity term folds away."""
        # base accelerating at -g
        V = [None] * nb
        A = [None] * nb
        V[0] = (0.0,) * 6
        A[0] = (0.0, 0.0, 0.0) + tuple(_c(-g) for g in gravity)
        for b in range(1, nb):
            p = parent[b]
            if b in body_jnt:
                i = m.jnt_dofadr[body_jnt[b]]
                Sdot = cross_motion(V[p], S[i])
                V[b] = vadd(V[p], vscale(qd[i], S[i]))
                A[b] = vadd(A[p], vscale(qd[i], Sdot))
            else:
                V[b], A[b] = V[p], A[p]
        Fb = [None] * nb
        for b in range(1, nb):
            Fb[b] = vadd(inertia_mul(Ib[b], A[b]), cross_force(V[b], inertia_mul(Ib[b], V[b])))
        for b in range(nb - 1, 0, -1):
            if parent[b] > 0:
                Fb[parent[b]] = vadd(Fb[parent[b]], Fb[b])
        return [sdot(S[i], Fb[dof_body[i]]) for i in range(nv)]

    return kinematics, rne


def make_gravity_bias(m: mujoco.MjModel):
    """-> bias(m_mjx, qpos) -> (nv,) generalised gravity force at rest (`qfrc_bias` at qvel = 0, as
    `smooth.rne` after `kinematics` and `com_pos` gives it), for a hinge-only tree."""
    kinematics, rne = _tree_parts(m)

    def bias(mx: mjx.Model, qpos: jax.Array) -> jax.Array:
        S, Ib = kinematics(mx, [qpos[i] for i in range(m.nq)])
        return jnp.stack([jnp.asarray(b, qpos.dtype) for b in rne(S, Ib, [0.0] * m.nv)])

    return bias


def make_tree_step(m: mujoco.MjModel):
    """-> step(m_mjx, d) -> d, one Euler step of `m` (checked with `check_tree_model`)."""
    check_tree_model(m)
    kinematics, rne = _tree_parts(m)
    nb, nv = m.nbody, m.nv
    dsbl = m.opt.disableflags
    ds = mujoco.mjtDisableBit
    springs = not dsbl & ds.mjDSBL_SPRING
    dampers = not dsbl & ds.mjDSBL_DAMPER
    clamp = not dsbl & ds.mjDSBL_CLAMPCTRL
    h = float(m.opt.timestep)
    parent = [int(p) for p in m.body_parentid]
    dof_body = [int(b) for b in m.dof_bodyid]
    dof_parent = np.asarray(m.dof_parentid)
    ancestors = [lean_step._ancestors(dof_parent, i) for i in range(nv)]
    ten = []  # (stiffness idx, [(qposadr, dofadr, coef)], lengthspring lo, hi)
    for t in range(m.ntendon):
        adr, num = m.tendon_adr[t], m.tendon_num[t]
        terms = [(int(m.jnt_qposadr[m.wrap_objid[w]]), int(m.jnt_dofadr[m.wrap_objid[w]]), _c(m.wrap_prm[w]))
                 for w in range(adr, adr + num)]
        ten.append((t, terms, float(m.tendon_lengthspring[t, 0]), float(m.tendon_lengthspring[t, 1])))
    act = [(int(m.jnt_dofadr[m.actuator_trnid[a, 0]]), _c(m.actuator_gear[a, 0]), _c(m.actuator_gainprm[a, 0]),
            bool(m.actuator_ctrllimited[a]) and clamp, float(m.actuator_ctrlrange[a, 0]),
            float(m.actuator_ctrlrange[a, 1])) for a in range(m.nu)]

    def step(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        qpos, qvel = d.qpos, d.qvel
        q = [qpos[i] for i in range(m.nq)]
        qd = [qvel[i] for i in range(nv)]
        S, Ib = kinematics(mx, q)
        # composite inertia of each subtree
        Ic_tree = list(Ib)
        for b in range(nb - 1, 0, -1):
            if parent[b] > 0:
                Ic_tree[parent[b]] = inertia_add(Ic_tree[parent[b]], Ic_tree[b])
        # M (+ armature + dt*damping for the implicit damping) as a dict over ancestor pairs
        Mfull = {}
        for i in range(nv):
            F = inertia_mul(Ic_tree[dof_body[i]], S[i])
            Mfull[i, i] = add(add(sdot(S[i], F), mx.dof_armature[i]), mul(h, mx.dof_damping[i]) if dampers else 0.0)
            for j in ancestors[i]:
                Mfull[i, j] = Mfull[j, i] = sdot(S[j], F)
        frc = [-b for b in rne(S, Ib, qd)]
        # passive forces
        for jn in range(m.njnt):
            if springs:
                a, i = m.jnt_qposadr[jn], m.jnt_dofadr[jn]
                frc[i] = sub(frc[i], mul(mx.jnt_stiffness[jn], sub(q[a], mx.qpos_spring[a])))
        if dampers:
            for i in range(nv):
                frc[i] = sub(frc[i], mul(mx.dof_damping[i], qd[i]))
        for t, terms, lo, hi in ten:
            L = sum_(*(mul(cf, q[a]) for a, _, cf in terms))
            force = 0.0
            if springs:
                k = mx.tendon_stiffness[t]
                force = jnp.where(L < lo, k * (lo - L), jnp.where(L > hi, k * (hi - L), 0.0))
            if dampers:
                Ld = sum_(*(mul(cf, qd[i]) for _, i, cf in terms))
                force = sub(force, mul(mx.tendon_damping[t], Ld))
            for _, i, cf in terms:
                frc[i] = add(frc[i], mul(cf, force))
        # actuators (fixed gain, joint transmission) and applied forces
        for a, (i, gear, gain, limited, lo, hi) in enumerate(act):
            u = d.ctrl[a]
            if limited:
                u = jnp.clip(u, lo, hi)
            frc[i] = add(frc[i], mul(mul(gear, gain), u))
        frc = [add(frc[i], d.qfrc_applied[i]) for i in range(nv)]
        # (M + dt D) qacc = frc by the tree L'DL, then semi-implicit Euler
        qacc = lean_step.tree_solve_entries(ancestors, Mfull, frc, sub=sub, mul=mul)
        qacc = jnp.stack([jnp.asarray(a, qvel.dtype) for a in qacc])
        qvel1 = qvel + h * qacc
        return d.replace(qpos=qpos + h * qvel1, qvel=qvel1, qacc=qacc, time=d.time + h)

    return step
