"""lean_step: mjx.step without the stages the arm model leaves empty (srcp_jax/envs/lean_step.py)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from conftest import mujoco_rollout
from srcp_jax import model as model_lib
from srcp_jax.envs import lean_step as ls
from srcp_jax.envs import physics_steps


def test_tree_solve_two_dof_by_hand():
    # dof 1 is a child of dof 0: M = [[2, 1], [1, 3]], b = [1, 2] -> x = [1/5, 3/5]
    x = ls.tree_solve(np.array([-1, 0]), jnp.array([[2.0, 1.0], [1.0, 3.0]]), jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(x), [0.2, 0.6], rtol=1e-6)


def test_tree_solve_two_independent_dofs_is_a_division():
    x = ls.tree_solve(np.array([-1, -1]), jnp.array([[4.0, 0.0], [0.0, 0.5]]), jnp.array([2.0, 3.0]))
    np.testing.assert_allclose(np.asarray(x), [0.5, 6.0], rtol=1e-6)


def test_tree_solve_matches_dense_solve_on_a_branching_tree():
    # tree 0 -> {1, 2}, 2 -> 3, 3 -> {4, 5}: M has non-zeros only between ancestors
    parent = np.array([-1, 0, 0, 2, 3, 3])
    n = len(parent)
    anc = [set() for _ in range(n)]
    for k in range(n):
        i = parent[k]
        while i != -1:
            anc[k].add(i)
            i = parent[i]
    rng = np.random.default_rng(0)
    J = rng.normal(size=(12, n))
    mask = np.array([[i == j or i in anc[j] or j in anc[i] for j in range(n)] for i in range(n)])
    M = (J.T @ J + n * np.eye(n)) * mask
    b = rng.normal(size=n)
    x = ls.tree_solve(parent, jnp.asarray(M, jnp.float32), jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(M, b), rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def arm():
    m = model_lib.load_model_from_xml(model_lib.build_mjcf(model_lib.ArmParams(), construction="rotor"))
    return m, mjx.put_model(m)


@pytest.mark.slow
def test_lean_step_equals_mujoco_over_50_steps(arm):
    # reference: MuJoCo C (float64) on the same model and state; the lean step runs in float32, so
    # single-precision rounding through 50 steps of a stiff model (measured 7e-7 rad, 7e-5 rad/s).
    # MuJoCo C rather than mjx.step: the same reference the tree step is checked against, and no
    # second (slow) CPU compile of the full MJX pipeline
    m, mx = arm
    r = np.random.default_rng(1)
    qpos, qvel = r.uniform(-1, 1, m.nq), r.uniform(-2, 2, m.nv)
    ctrl, frc = r.uniform(-20, 20, m.nu), r.uniform(-1, 1, m.nv)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    d = mjx.make_data(mx).replace(qpos=f32(qpos), qvel=f32(qvel), ctrl=f32(ctrl), qfrc_applied=f32(frc))
    b = jax.jit(lambda d: jax.lax.scan(lambda d, _: (ls.lean_step(mx, d), None), d, None, length=50)[0])(d)
    dc = mujoco_rollout(m, qpos, qvel, ctrl, frc, 50)
    assert np.abs(dc.qpos - qpos).max() > 1e-2  # the arm moved
    assert b.qpos.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(b.qpos), dc.qpos, atol=2e-5)
    np.testing.assert_allclose(np.asarray(b.qvel), dc.qvel, atol=2e-3)
    np.testing.assert_allclose(float(b.time), dc.time, rtol=1e-6)


def test_check_lean_model_names_what_it_cannot_do(arm):
    m, _ = arm
    ls.check_lean_model(m)  # the arm passes
    xml = model_lib.build_mjcf(model_lib.ArmParams(), construction="rotor").replace(
        '<flag contact="disable" limit="disable" frictionloss="disable"/>', '<flag limit="disable" frictionloss="disable"/>')
    with pytest.raises(ValueError, match="contact is enabled"):
        ls.check_lean_model(model_lib.load_model_from_xml(xml))
    m2 = mujoco.MjModel.from_xml_string('<mujoco><option integrator="RK4"/><worldbody><body><joint/>'
                                        '<geom size=".1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="integrator is not Euler"):
        ls.check_lean_model(m2)
    with pytest.raises(ValueError, match="physics step must be one of"):
        physics_steps.physics_step_fn("fast", m)
