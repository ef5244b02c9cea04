"""The env as a library concept: `envs.registry.EnvSpec` (every env description older checkpoints
hold still loads; round trips; 'auto' resolved once), `make`, the `Env` protocol and the state
fields every backend shares."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from srcp_jax import mdp
from srcp_jax.envs import base, registry
from srcp_jax.envs.mjx_env import RandomizationConfig
from srcp_jax.envs.registry import EnvSpec

MDP_D = mdp.MDPConfig().to_dict()

# env descriptions exactly as older versions of experiments/pretrain.py and informed_init.py wrote them
OLD_TOY = {"kind": "toy", "train_trajectories": 256, "eval_trajectories": 32, "mdp": MDP_D,
           "train_bank_seed": 0, "eval_bank_seed": 1}
OLD_MJX_NO_STEP = {"kind": "mjx", "train_trajectories": 1000, "eval_trajectories": 100, "mdp": MDP_D, "train_run": 0,
                   "cache_dir": "data/trajectories", "randomize": True, "eval_set": "validation"}
OLD_MJX = {**OLD_MJX_NO_STEP, "randomize": False, "physics_step": "tree"}
NEW_MJX = {**OLD_MJX, "randomize": True,
           "randomization": RandomizationConfig(enabled=True, payload_kg=(0.0, 1.5)).to_dict()}
OLD_LEARNED = {"kind": "learned", "model": "models/coarse_sim_h0_p0", "train_trajectories": 1000,
               "eval_trajectories": 20, "mdp": MDP_D}


def test_older_env_descriptions_load():
    assert EnvSpec.from_env_info(OLD_TOY) == EnvSpec(kind="toy")
    s = EnvSpec.from_dict(OLD_MJX_NO_STEP)  # before the physics step was recorded: lean
    assert s.physics_step == "lean" and s.randomization == RandomizationConfig(enabled=True)
    s = EnvSpec.from_dict(OLD_MJX)
    assert s.physics_step == "tree" and s.randomization == RandomizationConfig(enabled=False)
    s = EnvSpec.from_dict(NEW_MJX)
    assert s.randomization.payload_kg == (0.0, 1.5) and s.randomization.enabled
    s = EnvSpec.from_dict(OLD_LEARNED)
    assert (s.kind, s.model, s.eval_trajectories, s.train_run) == ("learned", "models/coarse_sim_h0_p0", 20, 0)
    assert EnvSpec.from_dict({k: v for k, v in OLD_TOY.items() if k != "mdp"}).mdp == mdp.MDPConfig()


def test_to_dict_writes_the_older_keys_and_round_trips():
    assert EnvSpec.from_dict(OLD_TOY).to_dict() == OLD_TOY
    assert EnvSpec.from_dict(NEW_MJX).to_dict() == NEW_MJX
    for d in (OLD_TOY, NEW_MJX, OLD_LEARNED, OLD_MJX_NO_STEP):
        s = EnvSpec.from_dict(d)
        assert EnvSpec.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    opt = EnvSpec(kind="toy", mdp=mdp.MDPConfig(correct_velocity=False))
    assert EnvSpec.from_dict(opt.to_dict()).mdp.correct_velocity is False


def test_spec_refuses_what_its_kind_does_not_take():
    with pytest.raises(ValueError, match="unknown EnvSpec fields"):
        EnvSpec.from_dict({**OLD_TOY, "bogus": 1})
    with pytest.raises(ValueError, match="kind must be one of"):
        EnvSpec(kind="warp")
    with pytest.raises(ValueError, match="physics_step applies to kind 'mjx' only"):
        EnvSpec(kind="toy", physics_step="tree")
    with pytest.raises(ValueError, match="randomization"):
        EnvSpec(kind="toy", randomization=RandomizationConfig(enabled=True))
    with pytest.raises(ValueError, match="never the test set"):
        EnvSpec(kind="mjx", eval_set="test")
    with pytest.raises(ValueError, match="needs model"):
        EnvSpec(kind="learned")
    with pytest.raises(ValueError, match="positive int"):
        EnvSpec(kind="toy", train_trajectories=0)


def test_auto_physics_step_is_resolved_once_by_the_spec():
    want = "lean" if jax.default_backend() == "cpu" else "tree"
    s = EnvSpec(kind="mjx")
    assert s.physics_step == "auto" and s.resolved().physics_step == want
    assert s.resolved().resolved() == s.resolved()
    assert EnvSpec(kind="mjx", physics_step="mjx").resolved().physics_step == "mjx"
    assert EnvSpec(kind="toy").resolved() == EnvSpec(kind="toy")


def test_make_builds_the_toy_envs_of_the_spec():
    from srcp_jax.envs.toy_env import ToyEnv, toy_bank

    spec = EnvSpec(kind="toy", train_trajectories=8, eval_trajectories=4, mdp=mdp.MDPConfig(omega=0.5))
    env, eval_env = registry.make(spec)
    assert isinstance(env, ToyEnv) and env.num_traj == 8 and eval_env.num_traj == 4
    assert env.mdp_cfg == eval_env.mdp_cfg == spec.mdp
    np.testing.assert_array_equal(np.asarray(env.bank_q), toy_bank(8, 0)[0])
    np.testing.assert_array_equal(np.asarray(eval_env.bank_q), toy_bank(4, 1)[0])
    env2, _ = registry.build_envs(spec.to_dict())
    np.testing.assert_array_equal(np.asarray(env2.bank_q), np.asarray(env.bank_q))


def test_backends_share_the_env_contract_and_state_fields():
    from srcp_jax.envs.learned_env import LearnedEnvState
    from srcp_jax.envs.mjx_env import MJXEnvState
    from srcp_jax.envs.toy_env import ToyEnv, ToyEnvState, toy_bank

    env = ToyEnv(*toy_bank(2, 0))
    assert isinstance(env, base.Env) and isinstance(env, base.BankEnv)
    common = [f.name for f in dataclasses.fields(base.EnvState)]
    assert len(common) == 10
    for cls, own in ((MJXEnvState, ["data", "phys", "seg"]), (ToyEnvState, ["q", "qd", "offset"]),
                     (LearnedEnvState, ["q", "qd"])):
        assert [f.name for f in dataclasses.fields(cls)] == common + own
    s = env.reset(jax.random.PRNGKey(0))
    assert isinstance(s, ToyEnvState) and int(s.t) == 0
    s1 = env.step(s, jax.numpy.full(env.action_size, 0.5))
    assert int(s1.t) == 1 and s1.obs.shape == (env.obs_size,)
