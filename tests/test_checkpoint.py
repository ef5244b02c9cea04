"""Checkpoints of the pretraining state (orbax) and the fine-tuning handoff, on the toy env (CPU):
round trip, restore-and-continue == uninterrupted, agent-only restore without a training script,
atomic writes, corrupt / missing checkpoints, MDP mismatch, handoff semantics."""

from __future__ import annotations

import json
import os
import runpy
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from srcp_jax import mdp
from srcp_jax.agents import SACConfig, triangular_lr
from srcp_jax.envs.toy_env import ToyEnv, toy_bank
from srcp_jax.training import PretrainConfig, Pretrainer, select_seed
from srcp_jax.training import checkpoint as ck

PCFG = PretrainConfig(num_envs=8, num_seeds=2, total_env_steps=320, updates_per_iteration=2, batch_size=32,
                      learning_starts=40, replay_capacity=1000, eval_every=0, eval_episodes=4, chunk_iterations=10)


def _script(name: str) -> dict:
    """An experiments/ script's functions, run from its file (scripts are entry points, not modules)."""
    return runpy.run_path(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", name))


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def env():
    return ToyEnv(*toy_bank(32, 0))


@pytest.fixture(scope="module")
def trainer(env):
    return Pretrainer(env, SACConfig(), PCFG)


@pytest.fixture(scope="module")
def trained(trainer):
    """Two chunks (updates running from iteration 4 on)."""
    s = trainer.init()
    for _ in range(2):
        s, _ = trainer.train_chunk(s)
    jax.block_until_ready(s)
    return s


@pytest.fixture
def saved(tmp_path, trainer, trained):
    d = tmp_path / "ckpt"
    p = ck.save(d, trained, ck.configs_of(trainer, {"kind": "toy", "train_bank_seed": 0}), include_replay=True)
    return d, p


@pytest.mark.slow
def test_round_trip(saved, trainer, trained, env):
    d, p = saved
    assert p.name == ck.step_name(2 * 10 * 8) and (d / "latest").read_text().strip() == p.name
    assert sorted(os.listdir(p)) == ["configs.json", "meta.json", "replay", "state"]
    meta = json.loads((p / "meta.json").read_text())
    assert meta["mdp_config_hash"] == env.mdp_cfg.config_hash() and meta["include_replay"]
    assert meta["seeds"] == [0, 1] and meta["iteration"] == 20
    r = ck.restore(d, trainer=trainer)
    assert leaves_equal(r.state, trained)
    assert r.state.agent.cfg == trainer.sac_cfg
    assert jax.tree.structure(r.state) == jax.tree.structure(trained)
    assert r.sac_cfg == trainer.sac_cfg and r.pretrain_cfg == trainer.pcfg and r.mdp_cfg == env.mdp_cfg
    assert r.env_info["kind"] == "toy" and r.env_steps == 160
    # everything that a resume needs is in there
    a = r.state.agent
    for part in (a.actor_params, a.critic_params, a.target_critic_params, a.actor_opt_state, a.critic_opt_state,
                 a.temp_opt_state, a.log_alpha, a.rng, a.step, r.state.rng, r.state.iteration, r.state.replay.data):
        assert jax.tree.leaves(part)
    assert int(r.state.replay.size[0]) == 160
    # restored arrays live on the default device as jax arrays
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(r.state))


@pytest.mark.slow
def test_agent_only_restore_without_training_script(saved, trained, env):
    d, _ = saved
    r = ck.restore(d)  # configs.json alone rebuilds the agent
    assert r.state is None and r.trainer is None
    assert leaves_equal(r.agent, trained.agent) and r.agent.cfg == trained.agent.cfg
    one = ck.load_agent(d, seed_index=1, mdp_cfg=env.mdp_cfg)
    assert leaves_equal(one, select_seed(trained.agent, 1))
    with pytest.raises(IndexError):
        ck.load_agent(d, seed_index=2)
    # with only an env, a fitting trainer is built and the whole state restored
    r2 = ck.restore(d, env)
    assert isinstance(r2.trainer, Pretrainer) and r2.trainer.sac_cfg == trained.agent.cfg
    assert leaves_equal(r2.state, trained)


@pytest.mark.slow
def test_resume_equals_uninterrupted(tmp_path, trainer, trained):
    # uninterrupted: two more chunks from `trained` (a restored copy, since chunks donate their input)
    d = tmp_path / "c"
    cfgs = ck.configs_of(trainer)
    ck.save(d, trained, cfgs)
    straight = ck.restore(d, trainer=trainer).state
    for _ in range(2):
        straight, m_straight = trainer.train_chunk(straight)
    # interrupted: one chunk, save, restore (as a fresh process would: from disk), one chunk
    s = ck.restore(d, trainer=trainer).state
    s, _ = trainer.train_chunk(s)
    ck.save(d, s, cfgs)
    resumed = ck.restore(d, trainer=trainer).state
    resumed, m_resumed = trainer.train_chunk(resumed)
    assert int(resumed.iteration) == int(straight.iteration) == 40
    np.testing.assert_array_equal(np.asarray(resumed.agent.step), np.asarray(straight.agent.step))
    np.testing.assert_array_equal(np.asarray(resumed.replay.size), np.asarray(straight.replay.size))
    for x, y in zip(jax.tree.leaves(resumed), jax.tree.leaves(straight)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=0)
    for k in m_straight:
        np.testing.assert_array_equal(np.asarray(m_resumed[k]), np.asarray(m_straight[k]), err_msg=k)
    assert trainer.trace_counts["train_chunk"] == 1


@pytest.mark.slow
def test_without_replay(tmp_path, trainer, trained):
    d = tmp_path / "noreplay"
    p = ck.save(d, trained, ck.configs_of(trainer), include_replay=False)
    assert not (p / "replay").exists()
    r = ck.restore(d, trainer=trainer)
    assert leaves_equal(r.state.agent, trained.agent) and leaves_equal(r.state.env_state, trained.env_state)
    assert int(r.state.replay.size.sum()) == 0 and r.state.replay.capacity == PCFG.replay_capacity
    assert r.replay_for_seed(0) is None
    # empty buffers: the next chunk collects learning_starts = 40 transitions (5 iterations of 8 envs)
    # before updating, so 10 - 4 = 6 iterations x 2 updates; resumed WITH replay all 10 iterations update
    _, m = trainer.train_chunk(r.state)
    assert np.asarray(m["train/num_updates"]).tolist() == [12.0, 12.0]
    ck.save(tmp_path / "withreplay", trained, ck.configs_of(trainer), include_replay=True)
    _, m = trainer.train_chunk(ck.restore(tmp_path / "withreplay", trainer=trainer).state)
    assert np.asarray(m["train/num_updates"]).tolist() == [20.0, 20.0]


@pytest.mark.slow
def test_atomic_keep_and_steps(tmp_path, trainer, trained, monkeypatch):
    d = tmp_path / "atomic"
    cfgs = ck.configs_of(trainer)
    good = ck.save(d, trained, cfgs, env_steps=100)
    real_save = ck._orbax_save

    def failing(path, flat):
        real_save(path, flat)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(ck, "_orbax_save", failing)
    with pytest.raises(OSError, match="disk full"):
        ck.save(d, trained, cfgs, env_steps=200)
    monkeypatch.setattr(ck, "_orbax_save", real_save)
    assert sorted(os.listdir(d)) == ["latest", good.name]  # no partial step, no temp dir left
    assert ck.latest_step(d) == good and ck.restore(d).path == good
    # re-saving the same step replaces it; `keep` prunes old steps; `step=` picks one
    for n in (300, 400, 500):
        ck.save(d, trained, cfgs, env_steps=n, keep=2)
    assert [p.name for p in ck.list_steps(d)] == [ck.step_name(400), ck.step_name(500)]
    assert ck.restore(d, step=400).path.name == ck.step_name(400)
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.restore(d, step=100)
    # `latest` lost: the newest complete step is used
    os.remove(d / "latest")
    assert ck.latest_step(d).name == ck.step_name(500)


@pytest.mark.slow
def test_corrupt_and_missing(saved, tmp_path, trainer):
    d, p = saved
    with pytest.raises(ck.CheckpointError, match=str(tmp_path / "nowhere")):
        ck.restore(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ck.CheckpointError, match="no complete checkpoint"):
        ck.restore(empty)
    # damaged array data: every file under state/ truncated
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    step = bad / p.name
    for root, _, files in os.walk(step / "state"):
        for f in files:
            with open(os.path.join(root, f), "r+b") as fh:
                fh.truncate(3)
    with pytest.raises(ck.CheckpointError, match=str(step / "state")):
        ck.restore(bad, trainer=trainer)
    # a deleted replay folder
    shutil.rmtree(d / p.name / "replay")
    with pytest.raises(ck.CheckpointError, match="replay"):
        ck.restore(d, trainer=trainer)
    # garbled JSON
    (d / p.name / "configs.json").write_text("{not json")
    with pytest.raises(ck.CheckpointError, match="configs.json"):
        ck.restore(d)


@pytest.mark.slow
def test_edited_configs_detected(saved):
    d, p = saved
    cj = json.loads((p / "configs.json").read_text())
    cj["mdp"]["l_q"] = 16.0
    (p / "configs.json").write_text(json.dumps(cj))
    with pytest.raises(ck.CheckpointError, match="hash"):
        ck.restore(d)


@pytest.mark.slow
def test_mdp_mismatch(saved, env):
    d, _ = saved
    other = ToyEnv(np.asarray(env.bank_q), np.asarray(env.bank_qd), np.asarray(env.bank_len),
                   mdp_cfg=mdp.MDPConfig(omega=0.5))
    with pytest.raises(ck.MDPMismatchError, match="omega"):
        ck.restore(d, other)
    with pytest.raises(ck.MDPMismatchError, match="omega"):
        ck.load_agent(d, mdp_cfg=other.mdp_cfg)


@pytest.mark.slow
def test_trainer_mismatch(saved, env):
    d, _ = saved
    import dataclasses

    t2 = Pretrainer(env, SACConfig(), dataclasses.replace(PCFG, num_envs=4))
    with pytest.raises(ck.CheckpointError, match="num_envs"):
        ck.restore(d, trainer=t2)
    t3 = Pretrainer(env, SACConfig(discount=0.9), PCFG)
    with pytest.raises(ck.CheckpointError, match="discount"):
        ck.restore(d, trainer=t3)
    with pytest.raises(ValueError, match="may only change"):
        ck.trainer_for(ck.read_configs(d), env, num_envs=3)


# ------------------------------------------------------------------------------------------------
# Handoff
# ------------------------------------------------------------------------------------------------


def _sched_counts(opt_state):
    return [int(s.count) for s in jax.tree.leaves(opt_state, is_leaf=ck._is_sched) if ck._is_sched(s)]


@pytest.mark.slow
def test_handoff_semantics(trained):
    pre = select_seed(trained.agent, 0)
    n = int(pre.step)
    assert n > 0 and _sched_counts(pre.actor_opt_state) == [n]
    carried = ("actor_params", "critic_params", "target_critic_params", "log_alpha")

    # default: networks and alpha carried; optimisers fresh; LR phase and update counter reset
    h = ck.handoff(pre)
    assert h.replay is None
    for f in carried:
        assert leaves_equal(getattr(h.agent, f), getattr(pre, f)), f
    fresh = optax.adam(1e-3).init(pre.actor_params)
    for x in jax.tree.leaves(h.agent.actor_opt_state):
        assert not np.any(np.asarray(x))  # zero moments, zero counts
    assert len(jax.tree.leaves(h.agent.actor_opt_state)) == len(jax.tree.leaves(fresh)) + 1
    assert int(h.agent.step) == 0 and _sched_counts(h.agent.critic_opt_state) == [0]
    assert float(triangular_lr(h.agent.cfg)(_sched_counts(h.agent.actor_opt_state)[0])) == pytest.approx(
        h.agent.cfg.lr_min)

    # keep_optimizer: Adam moments kept, LR phase reset
    h = ck.handoff(pre, keep_optimizer=True)
    mu_new = h.agent.critic_opt_state[0].mu
    assert leaves_equal(mu_new, pre.critic_opt_state[0].mu)
    assert _sched_counts(h.agent.critic_opt_state) == [0] and int(h.agent.step) == 0

    # both kept: identical agent
    h = ck.handoff(pre, keep_optimizer=True, keep_lr_phase=True)
    assert leaves_equal(h.agent, pre)

    # LR phase only: fresh moments, schedule continues at the pretrained count
    h = ck.handoff(pre, keep_lr_phase=True)
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(h.agent.actor_opt_state[0].mu))
    assert any(np.any(np.asarray(x)) for x in jax.tree.leaves(pre.actor_opt_state[0].mu))
    assert _sched_counts(h.agent.actor_opt_state) == [n] and int(h.agent.step) == n

    # a fine-tuning config with another LR schedule is accepted, other networks are not
    online = SACConfig(lr_period_updates=12_000)
    h = ck.handoff(pre, cfg=online, rng=jax.random.PRNGKey(7))
    assert h.agent.cfg == online and leaves_equal(h.agent.rng, jax.random.PRNGKey(7))
    with pytest.raises(ValueError, match="actor_hidden_sizes"):
        ck.handoff(pre, cfg=SACConfig(actor_hidden_sizes=(64, 64)))
    with pytest.raises(ValueError, match="ONE seed"):
        ck.handoff(trained.agent)

    # replay: carried only if asked
    buf = select_seed(trained.replay, 0)
    assert ck.handoff(pre, replay=buf).replay is None
    assert ck.handoff(pre, replay=buf, carry_replay=True).replay is buf
    with pytest.raises(ValueError, match="carry_replay"):
        ck.handoff(pre, carry_replay=True)
    host = ck.replay_to_host(buf)
    assert len(host) == int(buf.size) and host.insert_pos == int(buf.insert_pos)
    np.testing.assert_array_equal(host.data["obs"], np.asarray(buf.data.obs))


@pytest.mark.slow
def test_saved_leaves_are_plain_numpy(saved):
    """Portability: the orbax trees hold plain numpy arrays (no shardings / device types), raw
    uint32 keys; meta records the writer's jax version and backend."""
    d, p = saved
    flat = ck._orbax_restore(p / "state")
    assert all(isinstance(v, np.ndarray) for v in flat.values())
    assert flat["agent/rng"].dtype == np.uint32 and flat["rng"].dtype == np.uint32
    meta = json.loads((p / "meta.json").read_text())
    assert meta["written_by"]["jax"] == jax.__version__
    assert set(meta["leaves"]["state"]) == set(flat)
    assert jnp.asarray(flat["iteration"]).dtype == jnp.int32


def test_zero_size_leaves_round_trip(tmp_path):
    """orbax cannot store zero-size arrays (MJX's empty contact arrays): they are skipped on save
    and rebuilt from the template on restore."""
    tree = {"a": jnp.arange(3.0), "empty": jnp.zeros((0, 4), jnp.float32), "k": jnp.zeros((2,), jnp.uint32)}
    ck._orbax_save(tmp_path / "x", ck._to_numpy(tree))
    back = ck._fill(jax.eval_shape(lambda: tree), ck._orbax_restore(tmp_path / "x"), tmp_path / "x", "tree")
    assert back["empty"].shape == (0, 4) and leaves_equal(back, tree)


@pytest.mark.slow
def test_export_agents_to_small_online_checkpoints(saved, trained, tmp_path):
    """experiments/export_agents.py: each seed's agent as an online-format checkpoint that the
    driver policy and the online loop load; its actor equals the pretrained seed's."""
    from srcp_jax import policy
    from srcp_jax.training import online

    d, _ = saved
    _script("export_agents.py")["main"](["--checkpoint", str(d), "--out", str(tmp_path / "agents")])
    for i in range(2):
        st = online.load_checkpoint(tmp_path / "agents" / f"seed{i}")
        assert leaves_equal(st.agent.actor_params, select_seed(trained.agent, i).actor_params)
        assert leaves_equal(st.agent.critic_params, select_seed(trained.agent, i).critic_params)
        size = sum(f.stat().st_size for f in (tmp_path / "agents" / f"seed{i}").rglob("*") if f.is_file())
        assert size < 3_000_000  # small enough for a size-limited channel
    corr = policy.ReferenceCorrector.load(tmp_path / "agents" / "seed1" / "ckpt")
    assert corr.mdp_cfg == st.mdp_cfg


@pytest.mark.slow
def test_evaluate_cli_with_policy_runs_baseline_and_srcp(saved, tmp_path):
    """experiments/evaluate.py --policy: the baseline and the corrected controller on the same robot
    and trajectory, both in the JSON (the zero-shot Table I/II needs the pair)."""
    from srcp_jax import trajectories as trj

    d, _ = saved
    _script("export_agents.py")["main"](["--checkpoint", str(d), "--out", str(tmp_path / "agents")])
    path = trj.generate_trajectories(trj.TrajectoryConfig(), 1, seed=7).save(tmp_path / "one.npz")
    out = _script("evaluate.py")["main"](["--policy", str(tmp_path / "agents" / "seed1" / "ckpt"), "--trajectories", str(path),
                         "--payload", "0", "--out", str(tmp_path / "eval")])
    names = [e["controller"] for e in out["entries"]]
    assert names == ["id", "id+SRCP"]
    assert out["entries"][0]["policy_checkpoint"] is None and out["entries"][1]["policy_checkpoint"]
    for e in out["entries"]:
        assert np.isfinite(e["sum_error_1e-2rad"]) and e["sum_error_1e-2rad"] > 0
    # a random (untrained) correction does not track like the baseline: the two runs really differ
    assert out["entries"][0]["sum_error_1e-2rad"] != out["entries"][1]["sum_error_1e-2rad"]
