"""experiments/run_curves.py: validation curves of online runs and their options beyond the paper."""

import json
import runpy
from pathlib import Path

import pytest

from srcp_jax import mdp
from srcp_jax.agent_io import ONLINE_FORMAT
from srcp_jax.agents import sac

ROOT = Path(__file__).resolve().parents[1]


def _run(path: Path, finished: bool):
    (path / "ckpt" / "ep_000002").mkdir(parents=True)
    (path / "ckpt" / "latest").write_text("ep_000002")
    cfgs = {"sac": sac.SACConfig(actor_head_init="zeros").to_dict(), "mdp": mdp.MDPConfig(base_kp=0.4).to_dict(),
            "online": {"episodes": 5, "seed": 3}}
    (path / "ckpt" / "ep_000002" / "state.json").write_text(json.dumps({"format": ONLINE_FORMAT, "episode": 2, "configs": cfgs,
                                                                          "info": {}}))
    rows = [{"episode": 0, "sum_error_1e-2rad": 2.0, "ee_error_cm": 0.5, "aborts": 0, "n": 4},
            {"episode": 2, "sum_error_1e-2rad": 1.5, "ee_error_cm": 0.4, "aborts": 0, "n": 4}]
    (path / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if finished:
        (path / "summary.json").write_text(json.dumps({"trajectories_to_2x": 7}))
    return str(path)


def test_curves_and_options_of_a_finished_and_a_stopped_run(tmp_path):
    mod = runpy.run_path(str(ROOT / "experiments" / "run_curves.py"), run_name="run_curves")
    out = tmp_path / "o.json"
    mod["main"]([f"done={_run(tmp_path / 'a', True)}", f"stopped={_run(tmp_path / 'b', False)}", "--out", str(out)])
    runs = json.loads(out.read_text())["runs"]
    assert runs["done"]["finished"] and runs["done"]["trajectories_to_2x"] == 7
    assert not runs["stopped"]["finished"] and runs["stopped"]["trajectories_to_2x"] is None
    assert [e["sum_error_1e-2rad"] for e in runs["stopped"]["evals"]] == [2.0, 1.5]
    opts = runs["done"]["options"]
    assert opts["sac"] == {"actor_head_init": "zeros"} and opts["mdp"] == {"base_kp": [0.4] * 7}
    assert opts["online"] == {"episodes": 5, "seed": 3} and runs["done"]["episodes"] == 2
    with pytest.raises(SystemExit):
        mod["main"]([str(tmp_path / "a"), "--out", str(out)])  # no LABEL=
