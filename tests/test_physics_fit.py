"""Physics-based coarse simulator (srcp_jax.physics_fit): parameterisation round trip, parity of the
simulator with the CPU real robot's machinery, the one-step / open-loop definitions, recovery of
one known scaled parameter from synthetic data, the fit file and the MJX env hook. CPU, small."""

from __future__ import annotations

import math

import numpy as np
import pytest

from srcp_jax import model as model_lib
from srcp_jax import physics_fit as pf
from srcp_jax import real_robot as rr

from conftest import neutral_move

pytest.importorskip("scipy")


def _episode(move, sim_params=None, latency=0, key=""):
    """An Episode whose commands are the move's points 1..n-1 and whose readings come from a
    PhysicsSim with sim_params/latency (None: placeholder readings)."""
    q, qd = move
    ep = pf.Episode(q[0], q[1:], qd[1:], np.concatenate([q, qd], -1), key=key)
    if sim_params is not None:
        sim = pf.PhysicsSim(sim_params, latency)
        rd = sim.reset(ep.q0)
        obs = [np.r_[rd.q, rd.qd]]
        for t in range(len(ep.q_cmd)):
            rd = sim.step(ep.q_cmd[t], ep.qd_cmd[t])
            obs.append(np.r_[rd.q, rd.qd])
        ep.obs = np.array(obs)
    return ep


def test_param_vector_round_trip():
    rng = np.random.default_rng(0)
    for per_link in (False, True):
        space = pf.ParamSpace(per_link_mass=per_link)
        assert space.size == 35 + (8 if per_link else 1) + 2 and len(space.names()) == space.size
        lo, hi = space.bounds()
        x = rng.uniform(lo, hi)
        p = space.to_arm_params(x)
        np.testing.assert_allclose(space.from_arm_params(p), x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(p.sea_stiffness, np.asarray(space.base.sea_stiffness) * np.exp(x[:7]), rtol=1e-12)
        assert p.s1_spring_ref == pytest.approx(space.base.s1_spring_ref + x[-1])
        f = space.factors(x)
        assert f["sea_stiffness/s0"] == pytest.approx(math.exp(x[0])) and f["s1_spring_ref"] == pytest.approx(x[-1])
    sub = pf.ParamSpace(groups=("sea_stiffness",))
    assert sub.size == 7 and sub.to_arm_params(np.zeros(7)).sea_damping == sub.base.sea_damping
    with pytest.raises(ValueError):
        sub.to_arm_params(np.zeros(6))
    with pytest.raises(ValueError):
        pf.ParamSpace(groups=("mass",))


def test_identity_reproduces_nominal_and_real_robot_machinery(short_traj):
    space = pf.ParamSpace()
    assert space.to_arm_params(space.identity()) == model_lib.ArmParams()
    ep = _episode(short_traj)
    # the robot-interface path and the cached-plan path of PhysicsSim equal RealRobot's own loop:
    # nominal params without latency (hidden_seed=None) and with the robot's latency (test-only accessor)
    for kw in (dict(hidden_seed=None), dict(hidden_seed=0, noise=False, mismatch=False)):
        robot = rr.RealRobot(**kw)
        lat = robot._hidden_for_tests()["latency_steps"]
        rd = robot.reset(ep.q0)
        ref = [np.r_[rd.q, rd.qd]]
        for t in range(len(ep.q_cmd)):
            rd = robot.step(ep.q_cmd[t], ep.qd_cmd[t])
            ref.append(np.r_[rd.q, rd.qd])
        ref = np.array(ref)
        pred = pf.Evaluator([ep]).predict(space.to_arm_params(space.identity()), lat)[0]
        np.testing.assert_allclose(pred, ref[1:], rtol=0, atol=1e-9)
        sim = pf.PhysicsSim(model_lib.ArmParams(), lat)
        np.testing.assert_allclose(sim.reset(ep.q0).q, ref[0, :7], rtol=0, atol=1e-9)
        assert np.max(np.abs(pred - ref[1:])) < 1e-9
    assert lat > 0  # the second robot had a real latency


@pytest.mark.slow
def test_one_step_and_open_loop_definitions(short_traj):
    """On noise-free data from a model, that model has zero error in both metrics; others do not."""
    truth = model_lib.ArmParams().replace(sea_damping=(6.0, 3.0, 2.0, 2.0, 0.5, 0.5, 0.3), s1_spring_ref=-1.8)
    ep = _episode(short_traj, truth, latency=2)
    ev = pf.Evaluator([ep])
    m = ev.metrics(truth, 2)
    assert max(m["one_step_rmse"]["q_rad"]) < 1e-9 and max(m["open_loop_rmse"]["qd_rad_s"]) < 1e-9
    assert m["open_loop_rmse"]["n_points"] == m["one_step_rmse"]["n_transitions"] == ep.n - 1
    off = ev.metrics(model_lib.ArmParams(), 0)
    assert off["one_step_rmse"]["q_mean_rad"] > 1e-5 and off["open_loop_rmse"]["q_mean_rad"] > 1e-5


@pytest.mark.slow
def test_recovers_one_scaled_stiffness_and_latency():
    """Synthetic robot: nominal structure, SEA stiffness of S0 x 0.8, latency 3 ms. The fit (7
    stiffness factors free, default weak prior, latency grid 0/3/6) picks latency 3 and recovers S0
    within 1 % (measured: 0.801) and leaves the others within 1 % of 1."""
    truth = pf.ParamSpace(groups=("sea_stiffness",)).to_arm_params(np.r_[math.log(0.8), np.zeros(6)])
    train = [_episode(neutral_move(0.3, 1.5), truth, 3, "a")]
    val = [_episode(neutral_move(-0.2, 1.2), truth, 3, "b")]
    cfg = pf.FitConfig(groups=("sea_stiffness",), latency_grid=(0, 3, 6), max_evals=150, patience=3)
    fitted = pf.fit(train, val, cfg, log=None)
    f = fitted.space.factors(fitted.x)
    assert fitted.latency_steps == 3
    assert abs(f["sea_stiffness/s0"] / 0.8 - 1) < 0.01, f
    assert all(abs(f[f"sea_stiffness/{j}"] - 1) < 0.01 for j in ("s1", "e0", "e1", "w0", "w1", "w2")), f
    assert fitted.info["train_sims"] <= cfg.max_evals + fitted.space.size + 1
    assert fitted.info["best_val_cost"] < 1e-2


def test_fit_file_round_trip_and_mjx_env_hook(tmp_path, short_traj):
    space = pf.ParamSpace()
    x = np.linspace(-0.2, 0.2, space.size)
    fitted = pf.FittedPhysics(space.to_arm_params(x), 4, x, space, {"fit_wallclock_s": 1.0})
    path = pf.save_fit(fitted, tmp_path / "fit")
    back = pf.load_fit(tmp_path / "fit")
    assert back.arm_params == fitted.arm_params and back.latency_steps == 4
    np.testing.assert_allclose(back.x, x)
    kw = pf.mjx_env_kwargs(back)
    assert kw["params"] == fitted.arm_params and kw["latency_steps"] == 4
    pytest.importorskip("mujoco.mjx")
    q, qd = short_traj
    env = pf.make_mjx_env(back, q[None], qd[None], np.array([len(q)], np.int32))
    phys = env.nominal_phys()
    assert int(phys.latency) == 4
    np.testing.assert_allclose(np.asarray(phys.tendon_stiffness)[env.sea_tendons], fitted.arm_params.sea_stiffness,
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(phys.coulomb), fitted.arm_params.motor_coulomb, rtol=1e-6)
    assert path.name == "fit.json"
