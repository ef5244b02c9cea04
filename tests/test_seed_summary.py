"""experiments/seed_summary.py: one row over seeds from evaluate.py outputs."""

import json
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _eval(path, policy_sum, policy_ee, base_sum=6.0, base_ee=1.5):
    entries = [{"payload_kg": 0.0, "hidden_seed": 0, "sum_error_1e-2rad": base_sum, "ee_error_cm": base_ee,
                "aborts": 0, "n_trajectories": 10},
               {"payload_kg": 0.0, "hidden_seed": 0, "sum_error_1e-2rad": policy_sum, "ee_error_cm": policy_ee,
                "aborts": 1, "n_trajectories": 10, "policy_checkpoint": "ck", "policy_checkpoint_step": "ck/ep_1"}]
    path.write_text(json.dumps({"entries": entries}))
    return str(path)


def test_two_seeds_mean_ci_and_improvement_by_hand(tmp_path):
    mod = runpy.run_path(str(ROOT / "experiments" / "seed_summary.py"), run_name="seed_summary")
    files = [_eval(tmp_path / "a.json", 1.0, 0.25), _eval(tmp_path / "b.json", 3.0, 0.75)]
    (row,) = mod["summarize"](files)
    assert row["sum_error_1e-2rad"]["mean"] == pytest.approx(2.0)
    assert row["sum_error_1e-2rad"]["ci95"] == pytest.approx(12.706)  # t(0.975, 1) * sd 1.414 / sqrt(2)
    assert row["improvement_x"] == pytest.approx(3.0) and row["ee_improvement_x"] == pytest.approx(3.0)
    assert row["aborts"] == [1, 1] and len(row["sources"]) == 2
    with pytest.raises(ValueError, match="needs a baseline and a policy"):
        mod["summarize"]([_only_baseline(tmp_path)])


def _only_baseline(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"entries": [{"payload_kg": 0.0, "hidden_seed": 0, "sum_error_1e-2rad": 6.0,
                                          "ee_error_cm": 1.5, "aborts": 0, "n_trajectories": 10}]}))
    return str(p)
