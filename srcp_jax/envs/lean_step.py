"""`mjx.step` restricted to what the flexible-joint arm model uses (a profiled speed-up).

`mjx.step` with the Euler integrator runs the whole forward pipeline and then, to integrate the
joint damping implicitly, factorises M + dt*diag(damping) a second time:

    kinematics, com_pos, camlight, tendon, crb, tendon_armature, factor_m (1st Cholesky),
    collision, make_constraint, transmission, sensors, com_vel, passive, rne, tendon_bias,
    fwd_actuation, fwd_acceleration (1st solve -> qacc_smooth), [solver], euler (2nd Cholesky,
    2nd solve), advance.

For this model (no contacts, limits, friction loss, equality constraints, sensors, cameras,
lights, tendon armature or stateful actuators: `check_lean_model` asserts every one of these) the
first Cholesky and solve, the camera/light, collision, constraint and sensor stages produce
nothing the next step reads. `lean_step` runs the same MJX functions without them:

    kinematics, com_pos, tendon, crb, transmission, com_vel, passive, rne, fwd_actuation,
    L'DL factorisation of M + dt*diag(damping) (`tree_solve`), one solve, advance.

Same qpos/qvel as `mjx.step` (float64 on the CPU, 50 steps: within 3.5e-13; float32 in tests/test_lean_step.py),
so the control law and the parity test against the CPU real robot are unchanged. Fields the
skipped stages would have written (qacc_smooth, qfrc_smooth, qLD, sensordata ...) are not
maintained: `qacc` holds the implicit-damping acceleration the step used.
"""

from __future__ import annotations

import operator

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import forward as _fwd
from mujoco.mjx._src import passive as _passive
from mujoco.mjx._src import smooth as _smooth


def check_lean_model(m: mujoco.MjModel) -> None:
    """Raise ValueError naming the first feature of `m` that `lean_step` would get wrong."""
    d = mujoco.mjtDisableBit
    problems = []
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        problems.append("integrator is not Euler")
    if m.opt.disableflags & d.mjDSBL_EULERDAMP:
        problems.append("eulerdamp is disabled")
    if m.opt.disableflags & d.mjDSBL_ACTUATION:
        problems.append("actuation is disabled")
    for flag, name in ((d.mjDSBL_CONTACT, "contact"), (d.mjDSBL_LIMIT, "limit"),
                       (d.mjDSBL_FRICTIONLOSS, "frictionloss")):
        if not m.opt.disableflags & flag:
            problems.append(f"{name} is enabled")
    counts = {"neq": m.neq, "nsensor": m.nsensor, "ncam": m.ncam, "nlight": m.nlight, "na": m.na,
              "nflex": m.nflex}
    problems += [f"{k} = {v} (must be 0)" for k, v in counts.items() if v]
    if m.ntendon and np.any(m.tendon_armature != 0):
        problems.append("tendon armature is non-zero")
    if np.any(m.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        problems.append("a joint is not a hinge")
    if m.nv >= 60 or m.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE:
        problems.append("the mass matrix is sparse (lean_step factorises a dense M)")
    if problems:
        raise ValueError("lean_step does not support this model: " + "; ".join(problems))


def _ancestors(parent, k):
    out, i = [], int(parent[k])
    while i != -1:
        out.append(i)
        i = int(parent[i])
    return out


def tree_solve(parent, M: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """x = M^-1 b for a joint-space inertia M (nv, nv) of a kinematic tree, `parent` the dof
    parents (static). MuJoCo's own factorisation M = L' D L (mj_factorM: eliminate from the leaves,
    no fill-in because M[i, j] != 0 only for ancestor pairs), written out entry by entry: a few
    hundred fused multiply-adds instead of a batched dense Cholesky and two triangular solves."""
    n = M.shape[0]
    anc = [_ancestors(parent, k) for k in range(n)]
    A = {}
    for k in range(n):
        A[k, k] = M[k, k]
        for i in anc[k]:
            A[k, i] = M[k, i]
    return jnp.stack(tree_solve_entries(anc, A, [b[i] for i in range(n)]))


def tree_solve_entries(anc, A: dict, b: list, sub=operator.sub, mul=operator.mul) -> list:
    """The L'DL elimination and solve of `tree_solve` on ancestor-pair entries A[k, i] (i an
    ancestor of k, or i = k) and a list right-hand side; `sub`/`mul` may fold constants
    (`tree_step`). A is overwritten with the factor."""
    n = len(b)
    D = [None] * n
    for k in reversed(range(n)):
        D[k] = A[k, k]
        for i in anc[k]:
            tmp = A[k, i] / D[k]
            for j in [i] + anc[i]:
                A[i, j] = sub(A[i, j], mul(tmp, A[k, j]))
            A[k, i] = tmp
    x = list(b)
    for k in reversed(range(n)):
        for i in anc[k]:
            x[i] = sub(x[i], mul(A[k, i], x[k]))
    x = [x[k] / D[k] for k in range(n)]
    for k in range(n):
        for i in anc[k]:
            x[k] = sub(x[k], mul(A[k, i], x[i]))
    return x


def lean_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """One Euler step (semi-implicit velocity, implicit joint damping) of a model that passed
    `check_lean_model`. Pure; jit/vmap/scan like `mjx.step`."""
    d = _smooth.kinematics(m, d)
    d = _smooth.com_pos(m, d)
    d = _smooth.tendon(m, d)
    d = _smooth.crb(m, d)
    d = _smooth.transmission(m, d)
    impl = d._impl
    d = d.tree_replace({"_impl.actuator_velocity": impl.actuator_moment @ d.qvel,
                        "_impl.ten_velocity": impl.ten_J @ d.qvel})
    d = _smooth.com_vel(m, d)
    d = _passive.passive(m, d)
    d = _smooth.rne(m, d)
    d = _fwd.fwd_actuation(m, d)
    qfrc = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
    M = d._impl.M + jnp.diag(m.opt.timestep * m.dof_damping)
    qacc = tree_solve(m.dof_parentid, M, qfrc)
    d = d.replace(qfrc_smooth=qfrc, qacc=qacc)
    return _fwd._advance(m, d, d.act_dot, qacc)
