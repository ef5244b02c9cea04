"""benchmarks/merge_throughput.py: device parts merged into the committed results, never overwriting."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import merge_throughput as mt  # noqa: E402


def _part(commit="abc1234", device="gpu: H100 x1", n=16384, cps=1000.0):
    return {"rows": [{"workload": "full_env", "backend": "mjx-jax", "physics_step": "lean", "num_envs": n,
                      "control_steps_per_s": cps, "physics_steps_per_s": 50 * cps, "compile_s": 20.0}],
            "git_commit": commit, "device": device, "packages": {"jax": "x"}, "seeds": {"rng": [0]},
            "config_hash": "h", "config": {"num_envs": [n]}}


def test_merge_adds_rows_with_the_run_name_and_keeps_old_ones(tmp_path):
    into = tmp_path / "env_throughput.json"
    into.write_text(json.dumps({"note": "n", "rows": [{"run": "old", "num_envs": 1}], "runs": {"old": {}}}))
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_part(n=16384)))
    b.write_text(json.dumps(_part(n=65536, cps=2000.0)))
    mt.main(["--run", "new", "--into", str(into), str(a), str(b)])
    out = json.loads(into.read_text())
    assert [r["run"] for r in out["rows"]] == ["old", "new", "new"]
    assert [r["num_envs"] for r in out["rows"]] == [1, 16384, 65536]
    assert out["runs"]["new"]["git_commit"] == "abc1234" and set(out["runs"]["new"]["parts"]) == {"a.json", "b.json"}
    assert out["note"] == "n" and "old" in out["runs"]


def test_merge_refuses_a_taken_name_mixed_parts_and_empty_files(tmp_path):
    target = {"rows": [], "runs": {"old": {}}}
    with pytest.raises(ValueError, match="already in the results"):
        mt.merge(target, "old", [("a", _part())])
    with pytest.raises(ValueError, match="disagree on git_commit"):
        mt.merge(target, "new", [("a", _part()), ("b", _part(commit="fff0000"))])
    with pytest.raises(ValueError, match="more than once"):
        mt.merge(target, "new", [("x/a.json", _part()), ("y/a.json", _part())])
    with pytest.raises(ValueError, match="already in the results"):
        mt.merge({"rows": [{"run": "r0"}], "runs": {}}, "r0", [("a", _part())])
    with pytest.raises(ValueError, match="name no commit"):
        mt.merge(target, "new", [("a", _part(commit="unknown"))])
    with pytest.raises(ValueError, match="uncommitted"):
        mt.merge(target, "new", [("a", _part(commit="abc1234-dirty"))])
    assert mt.merge(target, "new", [("a", _part(commit="abc1234-dirty"))], allow_dirty=True)["rows"]
    with pytest.raises(ValueError, match="no rows"):
        mt.merge(target, "new", [("a", {"rows": []})])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    into = tmp_path / "t.json"
    into.write_text(json.dumps(target))
    with pytest.raises(SystemExit, match="cannot read"):
        mt.main(["--run", "new", "--into", str(into), str(bad)])
    assert json.loads(into.read_text()) == target  # untouched
