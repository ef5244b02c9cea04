"""Vectorised pretraining on the toy env (CPU): the toy env's MDP and episode convention, the
loop learns (beats the zero-correction baseline), K vmapped seeds equal K single-seed runs,
metrics are namespaced, no recompiles, the time limit, config validation and the CLI's overrides.

One trainer is compiled per module (single seed, then the same jit for two seeds)."""

from __future__ import annotations

import dataclasses
import os
import runpy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import mdp
from srcp_jax.agents import SACConfig
from srcp_jax.envs.toy_env import ABORT_PATH, ToyEnv, toy_bank
from srcp_jax.training import PretrainConfig, Pretrainer, select_seed, train
from srcp_jax.training.pretrain import mean_episode_steps

PCFG = PretrainConfig(num_envs=16, num_seeds=1, total_env_steps=6400, updates_per_iteration=16, batch_size=64,
                      learning_starts=500, replay_capacity=20_000, eval_every=3200, eval_episodes=16,
                      chunk_iterations=50, seed=0)


@pytest.fixture(scope="module")
def envs():
    return ToyEnv(*toy_bank(64, 0)), ToyEnv(*toy_bank(16, 1))


@pytest.fixture(scope="module")
def trainer(envs):
    return Pretrainer(envs[0], SACConfig(), PCFG, envs[1])


@pytest.fixture(scope="module")
def run(trainer):
    logged = []
    res = train(trainer, progress_fn=lambda step, m: logged.append((step, m)))
    return res, logged


# ------------------------------------------------------------------------------------------------
# Toy env
# ------------------------------------------------------------------------------------------------


def _episode(env, traj, u, tol=None):
    if tol is not None:
        env = ToyEnv(np.asarray(env.bank_q), np.asarray(env.bank_qd), np.asarray(env.bank_len), path_tolerance=tol)
    s = env.reset(jax.random.PRNGKey(0), traj)
    step = jax.jit(env.step)  # one compiled step instead of op-by-op dispatch
    out = []
    for _ in range(int(env.bank_len[traj]) - 1):
        s = step(s, u)
        out.append(s)
        if bool(s.terminal | s.truncated):
            break
    return s, out


@pytest.mark.slow
def test_toy_env_episode_convention_and_mdp(envs):
    env = envs[0]
    traj = 3
    L = int(env.bank_len[traj])
    u0 = jnp.full((14,), 0.5, jnp.float32)
    s0 = env.reset(jax.random.PRNGKey(1), traj)
    # the same MDP functions build the state
    p_r = mdp.reference_window(env.bank_q[traj], env.bank_qd[traj], env.bank_len[traj], 0)
    expect = mdp.make_obs(env.mdp_cfg, mdp.history_init(jnp.concatenate([s0.q, s0.qd])), *p_r)
    np.testing.assert_allclose(np.asarray(s0.obs), np.asarray(expect), atol=1e-6)
    assert s0.obs.shape == (env.obs_size,) and s0.obs.dtype == jnp.float32
    last, steps = _episode(env, traj, u0)
    assert len(steps) == L - 1  # the action at t corrects point t+1; truncated when L-1 is reached
    assert bool(last.truncated) and not bool(last.terminal)
    assert not any(bool(s.truncated) for s in steps[:-1])
    assert int(last.t) == L - 1
    # zero correction: the error after settling is at least the steady offset (corrections help)
    e_ss = np.abs(np.asarray(env.dynamics.steady_offset)).sum()
    assert float(last.metrics["e_q"]) > 0.5 * e_ss
    # different reset keys draw different trajectories
    reset = jax.jit(env.reset)
    trajs = {int(reset(jax.random.PRNGKey(k)).traj) for k in range(8)}
    assert len(trajs) > 1


@pytest.mark.slow
def test_toy_env_abort_and_correction_helps(envs):
    env = envs[0]
    u0 = jnp.full((14,), 0.5, jnp.float32)
    s, steps = _episode(env, 0, u0, tol=1e-4)  # every step violates a 1e-4 rad path tolerance
    assert len(steps) == 1 and bool(s.terminal) and not bool(s.truncated)
    assert int(s.metrics["abort_reason"]) == ABORT_PATH
    # an oracle that only removes the steady offset beats the baseline
    am = np.asarray(mdp.a_max(env.mdp_cfg))
    a = np.zeros(14)
    a[:7] = -np.asarray(env.dynamics.steady_offset)
    u_fix = jnp.asarray(0.5 + a / (2 * am), jnp.float32)
    err = lambda u: np.mean([float(x.metrics["e_q"]) for x in _episode(env, 0, u)[1]])  # noqa: E731
    assert err(u_fix) < 0.5 * err(u0)


# ------------------------------------------------------------------------------------------------
# The loop
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_learns_beats_baseline(run, trainer):
    res, logged = run
    assert res.stopped == "done" and res.env_steps == 6400
    assert [s for s, _ in res.evals] == [0, 3200, 6400]
    first, final = res.evals[0][1], res.evals[-1][1]
    base = res.baseline
    # the trained policy's mode beats the zero-correction baseline by a clear margin
    assert float(final["eval/improvement_x"][0]) > 1.5, final["eval/improvement_x"]
    assert float(final["eval/reward"][0]) > base["reward"] + 0.1
    assert float(final["eval/joint_err_sum_1e2rad"][0]) < float(first["eval/joint_err_sum_1e2rad"][0])
    np.testing.assert_allclose(final["eval/improvement_x"],
                               base["joint_err_sum_1e2rad"] / final["eval/joint_err_sum_1e2rad"], rtol=1e-6)
    # training reward rises, updates happen at the configured rate
    train_m = [m for _, m in logged if "train/reward" in m]
    assert len(train_m) == 8
    assert float(train_m[-1]["train/reward"][0]) > float(train_m[0]["train/reward"][0]) + 0.1
    first_upd = trainer.first_update_iteration
    assert first_upd == 31  # (31 + 1) * 16 >= 500
    assert float(train_m[0]["train/num_updates"][0]) == (50 - first_upd) * 16
    assert float(train_m[1]["train/num_updates"][0]) == 50 * 16
    assert int(res.state.agent.step[0]) == (8 * 50 - first_upd) * 16
    assert int(res.state.replay.size[0]) == 6400
    assert np.isfinite(train_m[-1]["train/critic_loss"]).all()
    assert float(train_m[-1]["episode/count"][0]) > 0


@pytest.mark.slow
def test_metrics_namespaced_and_no_recompile(run, trainer):
    _, logged = run
    keys = set().union(*(m.keys() for _, m in logged))
    assert keys and all(k.split("/")[0] in ("train", "eval", "episode") for k in keys)
    for k in ("train/critic_loss", "train/alpha", "train/lr", "episode/reward", "episode/joint_err_sum_1e2rad",
              "eval/e_q", "eval/e_v", "eval/reward", "eval/joint_err_sum_1e2rad", "eval/baseline_joint_err_sum_1e2rad",
              "eval/improvement_x"):
        assert k in keys, k
    for _, m in logged:
        for v in m.values():
            assert np.shape(v) == (1,)
    assert trainer.trace_counts["train_chunk"] == 1
    assert trainer.trace_counts["evaluate"] == 1
    assert trainer.trace_counts["baseline"] == 1  # the baseline is computed once
    assert trainer.trace_counts["init"] == 1  # ... without re-tracing init for its parameter shapes
    # derived LR period: 100 episodes x mean episode length (in updates, replay ratio 1)
    assert trainer.sac_cfg.lr_period_updates == round(100 * mean_episode_steps(trainer.env))
    # ... the only field resolved into the SACConfig; batch, replay and start stay PretrainConfig's
    assert dataclasses.replace(trainer.sac_cfg, lr_period_updates=SACConfig().lr_period_updates) == SACConfig()


@pytest.mark.slow
def test_vmapped_seeds_equal_single_seed_runs(trainer, run):
    del run  # compile the single-seed chunk first (shared)
    both = trainer.init(seeds=[5, 6])
    assert both.agent.step.shape == (2,)
    both, m2 = trainer.train_chunk(both)
    for i, seed in enumerate((5, 6)):
        one = trainer.init(seeds=[seed])
        one, m1 = trainer.train_chunk(one)
        a, b = jax.tree.leaves(select_seed(both, i)), jax.tree.leaves(one)
        assert len(a) == len(b)
        # Not bit-equal on every CPU: XLA:CPU may vectorise a batch of 2 seeds differently from 1
        # (on an AMD EPYC, 0.04 % of the replay entries differed by up to 7.9e-5 after the chunk's
        # updates; Intel Xeons gave equality to 1e-7). A seed mixed up with the other would differ by O(1).
        for x, y in zip(a, b):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=5e-4)
        for k in m1:
            np.testing.assert_allclose(np.asarray(m2[k])[i], np.asarray(m1[k])[0], rtol=1e-3, atol=5e-4, err_msg=k)
    # different seeds really differ
    assert not np.allclose(np.asarray(both.agent.log_alpha[0]), np.asarray(both.agent.log_alpha[1]))
    assert int(both.agent.step[0]) > 0


@pytest.mark.slow
def test_time_limit_stops_cleanly(trainer, run):
    del run
    state = trainer.init(seeds=[0])
    calls = []
    res = train(trainer, state, time_limit_s=1e-3, checkpoint_fn=lambda s, n: calls.append(n), evaluate=False)
    assert res.stopped == "time_limit" and res.chunks == 0 and res.env_steps == 0
    assert calls == []  # nothing ran, nothing to checkpoint


# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


def test_pretrain_config_roundtrip_and_validation():
    c = PretrainConfig()
    assert PretrainConfig.from_dict(c.to_dict()) == c
    assert c.utd == c.updates_per_iteration / c.num_envs
    assert c.replay_ratio_samples == c.utd * c.batch_size
    assert PCFG.num_chunks(6401) == 9 and PCFG.num_chunks() == 8
    with pytest.raises(ValueError, match="unknown PretrainConfig fields"):
        PretrainConfig.from_dict({**c.to_dict(), "num_env": 3})
    with pytest.raises(ValueError, match="num_envs"):
        PretrainConfig(num_envs=0)
    with pytest.raises(ValueError, match="replay_capacity"):
        PretrainConfig(num_envs=64, replay_capacity=32)
    with pytest.raises(ValueError, match="lr_period_updates"):
        PretrainConfig(lr_period_updates=-1)


def test_trainer_rejects_bad_setups(envs):
    env, eval_env = envs
    with pytest.raises(ValueError, match="obs/action size"):
        Pretrainer(env, SACConfig(obs_size=10), PCFG, eval_env)
    with pytest.raises(ValueError, match="eval_episodes"):
        Pretrainer(env, SACConfig(), dataclasses.replace(PCFG, eval_episodes=17), eval_env)
    other = ToyEnv(np.asarray(eval_env.bank_q), np.asarray(eval_env.bank_qd), np.asarray(eval_env.bank_len),
                   mdp_cfg=mdp.MDPConfig(omega=0.5))
    with pytest.raises(ValueError, match="omega"):
        Pretrainer(env, SACConfig(), PCFG, other)


def _cli_main():
    """experiments/pretrain.py's main, run from the file (the script is an entry point, not a module)."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "pretrain.py")
    return runpy.run_path(path)["main"]


def test_cli_overrides():
    from srcp_jax.cli import apply_pretrain_overrides

    s, p, applied = apply_pretrain_overrides(SACConfig(), PretrainConfig(), [
        "batch_size=512", "sac.discount=0.8", "actor_hidden_sizes=64,64", "lr_period_updates=none",
        "pretrain.eval_every=1e5", "target_entropy=-3.5"])
    assert p.batch_size == 512 and s.discount == 0.8 and s.actor_hidden_sizes == (64, 64)
    assert p.lr_period_updates is None and p.eval_every == 100_000 and s.target_entropy == -3.5
    assert applied["pretrain.batch_size"] == 512
    with pytest.raises(ValueError, match="unknown key 'batchsize'"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["batchsize=3"])
    with pytest.raises(ValueError, match="expected an integer"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["num_envs=1.5"])
    with pytest.raises(ValueError, match="PretrainConfig's"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["sac.batch_size=3"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["num_envs"])
    with pytest.raises(ValueError, match="num_envs must be a positive int"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["num_envs=0"])
    with pytest.raises(ValueError, match="policy must be one of"):
        apply_pretrain_overrides(SACConfig(), PretrainConfig(), ["policy=gauss"])


def test_cli_physics_step_resolves_to_what_runs():
    # a fresh MJX run records the step 'auto' resolves to on this backend, never 'auto'
    from srcp_jax.envs import registry

    want = "lean" if jax.default_backend() == "cpu" else "tree"
    assert registry.resolve_physics_step(None) == registry.resolve_physics_step("auto") == want
    assert registry.resolve_physics_step("tree") == "tree"
    assert registry.EnvSpec(kind="mjx").resolved().physics_step == want


def test_cli_rejects_bad_device_flags(capsys):
    main = _cli_main()
    base = ["--env", "toy", "--num-envs", "6", "--steps", "100", "--out", "/nonexistent/never_written"]
    cases = [(["--devices", "-1"], "--devices must be >= 0"),
             (["--coordinator", "127.0.0.1:1234"], "needs all of --coordinator, --num-processes and --process-id"),
             (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
              "--process-id must be in [0, --num-processes=2)"),
             (["--devices", "64"], "only 1 device(s) visible"),
             (["--physics-step", "tree"], "--physics-step applies to --env mjx only, got --env toy")]
    for extra, msg in cases:
        with pytest.raises(SystemExit) as e:
            main(base + extra)
        assert e.value.code == 2
        assert msg in capsys.readouterr().err, extra


def test_residual_mdp_reports_the_vendor_baseline_and_the_base_law(envs, trainer, run):
    """With a base law, u = 0.5 is the PI law: the baseline stays the vendor controller alone (the
    paper MDP's zero correction on the same episodes) and the base law is reported beside it."""
    res, _ = run
    resid = mdp.MDPConfig(base_kp=0.4, base_ki=0.3)
    tr, ev = (ToyEnv(np.asarray(e.bank_q), np.asarray(e.bank_qd), np.asarray(e.bank_len), mdp_cfg=resid) for e in envs)
    t = Pretrainer(tr, SACConfig(), PCFG, ev)
    state = t.init()
    m = t.evaluate(state)
    base = trainer.baseline(res.state)
    np.testing.assert_allclose(m["eval/baseline_joint_err_sum_1e2rad"], base["joint_err_sum_1e2rad"], rtol=1e-5)
    law = float(m["eval/base_law_joint_err_sum_1e2rad"][0])
    assert law < base["joint_err_sum_1e2rad"]  # the PI law removes the toy plant's steady offset
    assert "eval/base_law_joint_err_sum_1e2rad" not in trainer.evaluate(res.state)
