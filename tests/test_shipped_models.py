"""Every shipped policy in models/ loads as its model.json describes it, with its evaluations."""

import json
from pathlib import Path

import pytest

from srcp_jax import mdp, policy

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.parent for p in (ROOT / "models").glob("*/model.json") if (p.parent / "ckpt").is_dir())


def test_there_are_shipped_policies():
    assert len(SHIPPED) >= 4


@pytest.mark.parametrize("model", SHIPPED, ids=lambda p: p.name)
def test_shipped_policy_loads_as_described(model):
    desc = json.loads((model / "model.json").read_text())
    agent, mdp_cfg, step = policy.load_policy(str(model / "ckpt"))
    assert agent.cfg.action_size == desc["action_size"] == mdp.action_dim(mdp_cfg)
    assert mdp_cfg.config_hash() == desc["mdp_config_hash"]
    assert Path(step).name == desc["step"]
    evals = sorted(model.glob("eval_*.json"))
    assert evals, f"{model.name}: no evaluation JSON shipped"
    for e in evals:
        entries = json.loads(e.read_text())["entries"]
        assert any(x.get("controller") == "id+SRCP" for x in entries)
