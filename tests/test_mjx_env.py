"""MJX env (srcp_jax.envs.mjx_env): parity with the CPU real robot, episode flags, compile-once.

MJX on CPU is slow (the step compiles in ~25 s and runs ~3 s per 20 Hz step here), so the module
builds ONE env with a three-trajectory bank, jits `reset` and `step` once (module-scoped
fixtures) and runs one 12-point episode that every test shares.

Bank (all 12 points):
  0: the 12-point parity move (`short_traj`, 0.1 rad on every joint in 0.55 s),
  1: the same move reversed,
  2: starts 0.5 rad beyond S0's upper limit (the MDP clips the corrected reference to the limit,
     so after one step |q - q_f| ~ 0.5 rad > the 0.35 rad path tolerance: a forced safety abort
     that needs no second compiled env).
"""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("mujoco.mjx")

import jax.numpy as jnp  # noqa: E402

from srcp_jax import baxter_facts as bf  # noqa: E402
from srcp_jax import mdp  # noqa: E402
from srcp_jax import real_robot as rr  # noqa: E402
from srcp_jax.envs import mjx_env  # noqa: E402

# Tolerances of the parity test (float32 MJX vs float64 MuJoCo C). Measured over the 11 steps:
# obs within ~1e-4, rewards within ~5e-6; the bounds leave ~10x headroom.
OBS_TOL = 1e-3
REWARD_TOL = 1e-4
ACTION_SEED = 1234


@pytest.fixture(scope="module")
def bank(short_traj):
    q, qd = short_traj
    q = q.astype(np.float32).astype(np.float64)  # what the env stores; the CPU side gets the same
    qd = qd.astype(np.float32).astype(np.float64)
    q_bad = np.repeat(q[:1], len(q), axis=0)
    q_bad[:, 0] = bf.Q_UPPER[0] + 0.5
    bq = np.stack([q, q[::-1], q_bad])
    bqd = np.stack([qd, -qd[::-1], np.zeros_like(qd)])
    return bq, bqd, np.full(3, len(q), np.int32)


@pytest.fixture(scope="module")
def env(bank):
    return mjx_env.MJXEnv(*bank)


@pytest.fixture(scope="module")
def jitted(env):
    traces = {"step": 0, "reset": 0}

    def reset(key):
        traces["reset"] += 1
        return env.reset(key)

    def step(state, u):
        traces["step"] += 1
        return env.step(state, u)

    return jax.jit(reset), jax.jit(step), traces


def _key_for_traj(reset_fn, index, n_keys=64):
    for k in range(n_keys):
        s = reset_fn(jax.random.PRNGKey(k))
        if int(s.traj) == index:
            return s
    raise AssertionError(f"no key in 0..{n_keys - 1} draws trajectory {index}")


@pytest.fixture(scope="module")
def actions(bank):
    L = int(bank[2][0])
    return np.random.default_rng(ACTION_SEED).uniform(0.0, 1.0, size=(L - 1, mdp.ACTION_SIZE)).astype(np.float32)


@pytest.fixture(scope="module")
def mjx_episode(jitted, actions):
    """Reset on trajectory 0 and run its full episode (11 steps) with the random actions."""
    reset, step, _ = jitted
    s = _key_for_traj(reset, 0)
    states = [s]
    for u in actions:
        s = step(s, jnp.asarray(u))
        states.append(s)
    return jax.device_get(states)


@pytest.fixture(scope="module")
def cpu_episode(env, bank, actions):
    """The same MDP on the CPU real robot, mirroring MJXEnv.reset/step with the mdp functions."""
    cfg = env.mdp_cfg
    bq, bqd, blen = bank
    q_ref, qd_ref, L = bq[0], bqd[0], int(blen[0])
    robot = rr.RealRobot(hidden_seed=None)
    rd = robot.reset(q_ref[0], settle_s=0.0)
    hist = mdp.history_init(np.concatenate([rd.q, rd.qd]))
    p_r0, p_r1, p_r2 = mdp.reference_window(q_ref, qd_ref, L, 0)
    carry = mdp.carry_init(cfg, p_r0[:7], p_r0[7:])
    obs, rewards, aborted = [np.asarray(mdp.make_obs(cfg, hist, p_r0, p_r1, p_r2))], [], []
    for t, u in enumerate(actions):
        _, p_r1, _ = mdp.reference_window(q_ref, qd_ref, L, t)
        carry, q_f, qd_f, a, _ = mdp.apply_action(cfg, carry, jnp.asarray(u), p_r1[:7], p_r1[7:])
        rd = robot.step(np.asarray(q_f, np.float64), np.asarray(qd_f, np.float64))
        r, _ = mdp.reward(cfg, rd.q, rd.qd, p_r1[:7], p_r1[7:], a)
        hist = mdp.history_push(hist, np.concatenate([rd.q, rd.qd]), a)
        obs.append(np.asarray(mdp.make_obs(cfg, hist, *mdp.reference_window(q_ref, qd_ref, L, t + 1))))
        rewards.append(float(r))
        aborted.append(rd.aborted)
    return np.stack(obs), np.array(rewards), np.array(aborted)


@pytest.mark.slow
def test_reset_matches_bank_start(mjx_episode, bank, env):
    s0 = mjx_episode[0]
    assert int(s0.traj) == 0 and int(s0.t) == 0
    qpos = np.asarray(s0.data.qpos)
    q0 = bank[0][0, 0]
    # links exactly at the start point, motors pre-deflected so the springs carry gravity (S1 leads)
    np.testing.assert_allclose(qpos[env.idx.link_qpos], q0, atol=1e-6)
    defl = qpos[env.idx.motor_qpos] - qpos[env.idx.link_qpos]
    assert defl[1] < -1e-3
    p_o = np.concatenate([q0, bank[1][0, 0]])
    obs_p_o_t = np.asarray(s0.obs)[mdp.OBS_SLICES["p_o_t"]]
    np.testing.assert_allclose(obs_p_o_t, np.asarray(mdp.scale_point(env.mdp_cfg, p_o)), atol=1e-5)
    assert not bool(s0.terminal) and not bool(s0.truncated)


@pytest.mark.slow
def test_parity_with_cpu_real_robot(mjx_episode, cpu_episode):
    obs_cpu, rew_cpu, aborted_cpu = cpu_episode
    obs_mjx = np.stack([np.asarray(s.obs) for s in mjx_episode])
    rew_mjx = np.array([float(s.reward) for s in mjx_episode[1:]])
    assert not aborted_cpu.any()
    assert not any(bool(s.terminal) for s in mjx_episode)
    obs_err = np.abs(obs_mjx - obs_cpu).max()
    rew_err = np.abs(rew_mjx - rew_cpu).max()
    assert obs_err < OBS_TOL, f"max |obs_mjx - obs_cpu| = {obs_err:.2e}"
    assert rew_err < REWARD_TOL, f"max |r_mjx - r_cpu| = {rew_err:.2e}"
    print(f"parity: max |obs diff| = {obs_err:.2e}, max |reward diff| = {rew_err:.2e}")
    # the comparison is not vacuous: the robot moved and the rewards are informative
    assert np.abs(obs_cpu[-1] - obs_cpu[0]).max() > 0.05
    assert 0.0 < rew_cpu.min() and rew_cpu.max() < 1.0


@pytest.mark.slow
def test_truncated_only_at_trajectory_end(mjx_episode, bank):
    L = int(bank[2][0])
    assert len(mjx_episode) == L  # reset + L-1 steps
    flags = [bool(s.truncated) for s in mjx_episode[1:]]
    assert flags == [False] * (L - 2) + [True]
    assert [int(s.t) for s in mjx_episode] == list(range(L))


@pytest.mark.slow
def test_reset_draws_trajectories_from_bank(jitted, bank):
    reset, _, _ = jitted
    drawn = [int(reset(jax.random.PRNGKey(k)).traj) for k in range(16)]
    assert set(drawn) <= {0, 1, 2}
    assert len(set(drawn)) >= 2, drawn
    # the reset observation carries the drawn trajectory's next reference point p_r(1)
    cfg = mdp.MDPConfig()
    for k in range(4):
        s = reset(jax.random.PRNGKey(k))
        i = int(s.traj)
        p_r1 = np.concatenate([bank[0][i, 1], bank[1][i, 1]])
        np.testing.assert_allclose(np.asarray(s.obs)[mdp.OBS_SLICES["p_r_tp1"]],
                                   np.asarray(mdp.scale_point(cfg, p_r1)), atol=1e-6)


@pytest.fixture(scope="module")
def abort_transition(jitted):
    reset, step, _ = jitted
    s = _key_for_traj(reset, 2)
    u = jnp.asarray(np.full(mdp.ACTION_SIZE, 0.5, np.float32))  # same aval as the episode's actions
    return jax.device_get(step(s, u))


@pytest.mark.slow
def test_terminal_on_path_tolerance_abort(abort_transition):
    s = abort_transition
    assert bool(s.terminal)
    assert not bool(s.truncated)
    assert int(s.metrics["abort_reason"]) == mjx_env.ABORT_PATH
    assert np.isfinite(np.asarray(s.obs)).all()


@pytest.mark.slow
def test_step_compiles_once(mjx_episode, abort_transition, jitted):
    _, _, traces = jitted
    # 11 episode steps + 1 abort step, from reset states and from step states: one trace.
    assert traces["step"] == 1, traces
    assert traces["reset"] == 1, traces


@pytest.mark.slow
def test_dynamics_recorder_on_the_env_matches_the_robot_recorder(env, bank):
    """srcp_jax.dynamics_data.record_env (the recorder on the vectorised env) on the module's bank:
    the same random corrections as the robot recorder (same seed), readings equal to the CPU
    robot's within the parity tolerance, and the forced-abort trajectory flagged and padded."""
    from srcp_jax import dynamics_data as dd
    from srcp_jax import trajectories as tr

    bq, bqd, blen = bank
    N, T = bq.shape[:2]
    z = np.zeros
    trajs = tr.TrajectorySet(q=bq, qd=bqd, qdd=z(bq.shape), lengths=blen.astype(np.int64),
                             mask=np.ones((N, T), bool), n_waypoints=np.full(N, 2), waypoints_q=z((N, 2, 7)),
                             waypoint_steps=z((N, 2), np.int64), waypoint_pos=z((N, 2, 3)), waypoint_rot=z((N, 2, 3, 3)),
                             metadata={"config": {"dt": 0.05}})
    ds = dd.record_env(env, trajs, n=3, correction_scale=1.0, seed=7, batch_size=3)
    e = ds.extras
    assert e["q_obs"].shape == (3, T, 7) and ds.metadata["dynamics_data"]["n_aborted"] == 1
    assert e["aborted"].tolist() == [False, False, True] and e["n_reached"].tolist() == [T, T, 2]
    np.testing.assert_allclose(e["q_obs"][2, 2:], np.repeat(e["q_obs"][2, 1:2], T - 2, 0))  # padded after abort

    class NoSettle:  # the env starts at equilibrium without settling; so does this robot
        def __init__(self):
            self.r = rr.RealRobot(hidden_seed=None)

        def reset(self, q0):
            return self.r.reset(q0, settle_s=0.0)

        def step(self, q, qd):
            return self.r.step(q, qd)

    ref = dd.record_one(NoSettle(), trajs, 0, 1.0, 7)
    np.testing.assert_array_equal(e["u"][0], ref["u"])  # identical corrections
    assert e["amplitude"][0] == pytest.approx(float(ref["amplitude"])) and e["amplitude"][0] > 0
    np.testing.assert_allclose(e["q_cmd"][0], ref["q_cmd"], atol=1e-5)
    np.testing.assert_allclose(e["q_obs"][0], ref["q_obs"], atol=OBS_TOL)
    np.testing.assert_allclose(e["qd_obs"][0], ref["qd_obs"], atol=20 * OBS_TOL)
    assert np.abs(ref["q_obs"][-1] - ref["q_obs"][0]).max() > 0.05  # the arm moved


def test_reset_equilibrium_is_the_cpu_static_equilibrium(env, bank):
    """The env's gravity-only reset equilibrium (kinematics + com_pos + rne) puts each motor where
    the CPU real robot's reset does (mj_forward's link-side gravity minus the S1 spring, then
    model.static_equilibrium), here on the nominal model at the bank's start."""
    import mujoco

    from srcp_jax import model as model_lib

    q0 = bank[0][0, 0]
    m, idx = env.m_cpu, env.idx
    d = mujoco.MjData(m)
    d.qpos[:] = model_lib.static_equilibrium(m, idx, q0, np.zeros(7))
    mujoco.mj_forward(m, d)
    spring = np.zeros(7)
    spring[1] = -m.jnt_stiffness[env.s1_jnt] * (q0[1] - m.qpos_spring[idx.link_qpos[1]])
    want = model_lib.static_equilibrium(m, idx, q0, d.qfrc_bias[idx.link_dof] - spring)
    got = np.asarray(jax.jit(env._equilibrium)(env._model(env.nominal_phys()), jnp.asarray(q0, jnp.float32)).qpos)
    np.testing.assert_allclose(got, want, atol=2e-6)


def _dots(text):
    return [ln for ln in text.splitlines() if "dot_general" in ln]


def _loose(dots):
    return [ln.strip()[:160] for ln in dots if "precision = [HIGHEST, HIGHEST]" not in ln]


@pytest.mark.slow
def test_physics_and_controller_matmuls_are_full_float32(env):
    """Every matmul the env's reset and step trace carries precision HIGHEST, so a GPU cannot run
    them as TF32: on an H100 the default precision moved the parity episode's observations by
    4.3e-2 (> OBS_TOL). The step's matmuls: the feed-forward RNE's 10 (every physics step) plus
    the physics' own (lean: 75, mjx: 79, tree: none, it is elementwise), each physics step also
    checked on its own. A plain jnp matmul gets DEFAULT, so the check can tell them apart."""
    from mujoco import mjx

    from srcp_jax.envs import physics_steps

    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    u = jax.ShapeDtypeStruct((mdp.ACTION_SIZE,), jnp.float32)
    texts = {"reset": jax.jit(env.reset).lower(jax.random.PRNGKey(0)).as_text(),
             "step": jax.jit(env.step).lower(s, u).as_text()}
    for name, text in texts.items():
        dots = _dots(text)
        if name == "step":  # the reset's static load is elementwise (tree_step.make_gravity_bias)
            assert len(dots) >= 10, f"step ({env.physics_step}): only {len(dots)} dot_general traced"
        assert not _loose(dots), f"{name}: {len(_loose(dots))} of {len(dots)} not at HIGHEST: {_loose(dots)[0]}"
    d = mjx.make_data(env.mx)
    for name, want in (("lean", 75), ("mjx", 79)):
        dots = _dots(jax.jit(physics_steps.physics_step_fn(name, env.m_cpu)).lower(env.mx, d).as_text())
        assert len(dots) >= want and not _loose(dots), (name, len(dots), _loose(dots)[:1])
    plain = _dots(jax.jit(lambda a: a @ a).lower(jnp.ones((3, 3))).as_text())
    assert plain and _loose(plain)
