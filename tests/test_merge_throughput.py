"""benchmarks/merge_throughput.py: device parts merged into the committed results, never overwriting."""

import json
import os
import runpy

import pytest

from srcp_jax.provenance import merge_result_rows as merge

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


def _main(script: str):
    """A benchmarks/ script's main, run from its file (scripts are entry points, not modules)."""
    return runpy.run_path(os.path.join(BENCH, script))["main"]


def _part(commit="abc1234", device="gpu: H100 x1", n=16384, cps=1000.0):
    return {"rows": [{"workload": "full_env", "backend": "mjx-jax", "physics_step": "lean", "num_envs": n,
                      "control_steps_per_s": cps, "physics_steps_per_s": 50 * cps, "compile_s": 20.0}],
            "git_commit": commit, "device": device, "packages": {"jax": "x"}, "seeds": {"rng": [0]},
            "config_hash": "h", "config": {"num_envs": [n]}}


def test_merge_adds_rows_with_the_run_name_and_keeps_old_ones(tmp_path):
    into = tmp_path / "env_throughput.json"
    into.write_text(json.dumps([{"run": "old", "num_envs": 1}]))
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_part(n=16384)))
    b.write_text(json.dumps(_part(n=65536, cps=2000.0)))
    _main("merge_throughput.py")(["--run", "new", "--into", str(into), str(a), str(b)])
    out = json.loads(into.read_text())
    assert isinstance(out, list) and [r["run"] for r in out] == ["old", "new", "new"]
    assert [r["num_envs"] for r in out] == [1, 16384, 65536]
    assert [r.get("part") for r in out] == [None, "a.json", "b.json"]
    assert all(r["git_commit"] == "abc1234" and r["device"] == "gpu: H100 x1" and r["config_hash"] == "h"
               for r in out[1:])
    assert out[0] == {"run": "old", "num_envs": 1}


def test_merge_refuses_a_taken_name_mixed_parts_and_empty_files(tmp_path):
    target = [{"run": "old", "num_envs": 1}]
    with pytest.raises(ValueError, match="already in the results"):
        merge(target, "old", [("a", _part())])
    with pytest.raises(ValueError, match="disagree on git_commit"):
        merge(target, "new", [("a", _part()), ("b", _part(commit="fff0000"))])
    with pytest.raises(ValueError, match="more than once"):
        merge(target, "new", [("x/a.json", _part()), ("y/a.json", _part())])
    with pytest.raises(ValueError, match="already in the results"):
        merge([{"run": "r0"}], "r0", [("a", _part())])
    with pytest.raises(ValueError, match="not a list of rows"):
        merge({"rows": [], "runs": {}}, "new", [("a", _part())])
    with pytest.raises(ValueError, match="name no commit"):
        merge(target, "new", [("a", _part(commit="unknown"))])
    with pytest.raises(ValueError, match="uncommitted"):
        merge(target, "new", [("a", _part(commit="abc1234-dirty"))])
    assert len(merge(target, "new", [("a", _part(commit="abc1234-dirty"))], allow_dirty=True)) == 2
    with pytest.raises(ValueError, match="no rows"):
        merge(target, "new", [("a", {"rows": []})])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    into = tmp_path / "t.json"
    into.write_text(json.dumps(target))
    with pytest.raises(SystemExit, match="cannot read"):
        _main("merge_throughput.py")(["--run", "new", "--into", str(into), str(bad)])
    assert json.loads(into.read_text()) == target  # untouched


@pytest.mark.slow
def test_env_throughput_refuses_to_write_over_a_merged_results_file(tmp_path):
    merged = tmp_path / "env_throughput.json"
    merged.write_text(json.dumps([{"run": "old", "num_envs": 1}]))
    with pytest.raises(SystemExit):
        _main("env_throughput.py")(["--out", str(merged), "--num-envs", "1"])
    assert json.loads(merged.read_text()) == [{"run": "old", "num_envs": 1}]  # untouched


def test_git_commit_prefers_the_named_commit_over_the_copy_s_git(monkeypatch):
    """On a device machine the copy's .git can be stale, so $SRCP_GIT_COMMIT wins; without it the
    recorded commit is this checkout's HEAD (40 hex digits, + '-dirty' for an uncommitted tree)."""
    import re

    from srcp_jax import provenance

    monkeypatch.setenv("SRCP_GIT_COMMIT", "cd956bb")
    assert provenance.git_commit() == "cd956bb (from SRCP_GIT_COMMIT)"
    monkeypatch.delenv("SRCP_GIT_COMMIT")
    got = provenance.git_commit()
    assert got == "unknown" or re.fullmatch(r"[0-9a-f]{40}(-dirty)?", got), got
