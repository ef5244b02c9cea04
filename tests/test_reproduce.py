"""experiments/reproduce_paper.py: its statistics (srcp_jax.eval_jobs) by hand, and the whole
pipeline on tiny settings (online runs, informed init on the committed coarse simulator, test-set
evaluation, tables, figures, summary), then the notebooks executed on its output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from srcp_jax import eval_jobs

ROOT = Path(__file__).resolve().parents[1]


def test_across_seeds_t_interval_by_hand():
    r = eval_jobs.across_seeds([1.0, 2.0, 3.0])
    assert r["mean"] == pytest.approx(2.0)
    assert r["ci95"] == pytest.approx(4.303 * 1.0 / np.sqrt(3.0), rel=1e-6)  # t_{0.975, 2} sd / sqrt(n)
    assert eval_jobs.across_seeds([5.0])["ci95"] is None


def test_pooled_columns_by_hand():
    def entry(errs, ee):
        je = np.asarray(errs, float)
        return {"per_trajectory_joint_error_1e-2rad": je.tolist(), "per_trajectory_sum_error_1e-2rad": je.sum(1).tolist(),
                "per_trajectory_ee_error_cm": ee, "per_joint_error_1e-2rad": je.mean(0).tolist(),
                "sum_error_1e-2rad": float(je.sum(1).mean()), "ee_error_cm": float(np.mean(ee)), "aborts": 1,
                "n_trajectories": len(errs), "smoothness": {"jerk_rms": 2.0}}

    a = entry([[1] * 7, [3] * 7], [1.0, 3.0])  # trajectory Σ 7, 21: seed mean 14
    b = entry([[2] * 7, [4] * 7], [2.0, 4.0])  # trajectory Σ 14, 28: seed mean 21
    c = eval_jobs.pooled([a, b])
    assert c["sum_error_1e-2rad"] == pytest.approx(17.5)
    assert c["sum_error_sd_1e-2rad"] == pytest.approx(np.std([7, 21, 14, 28], ddof=1))  # pooled over 4 trajectories
    assert c["ee_error_cm"] == pytest.approx(2.5) and c["aborts_per_100"] == pytest.approx(50.0)
    assert c["sum_error_across_seeds"]["ci95"] == pytest.approx(12.706 * np.std([14, 21], ddof=1) / np.sqrt(2))


def _exec_notebook(path: Path, env: dict):
    nb = json.loads(path.read_text())
    old = dict(os.environ)
    os.environ.update(env)
    cwd = os.getcwd()
    os.chdir(path.parent)
    try:
        ns: dict = {}
        for cell in nb["cells"]:
            if cell["cell_type"] == "code":
                exec(compile("".join(cell["source"]), f"{path.name}", "exec"), ns)  # noqa: S102
    finally:
        os.chdir(cwd)
        os.environ.clear()
        os.environ.update(old)


@pytest.mark.slow
def test_pipeline_end_to_end_tiny_and_notebooks(tmp_path):
    out, work = tmp_path / "res", tmp_path / "work"
    cmd = [sys.executable, str(ROOT / "experiments" / "reproduce_paper.py"), "--preset", "quick", "--episodes", "3",
           "--ii-episodes", "3", "--test-n", "2", "--eval-every", "0", "--eval-trajectories", "1", "--jobs", "2",
           "--coarse-sim", str(ROOT / "models" / "coarse_sim_h0_p0"), "--out", str(out), "--runs-dir", str(work),
           "--online-arg=--max-train-length=80", "--online-arg=--train-trajectories=16", "--mean-inference", "--no-tqdm",
           "--methods", "random,informed,shipped,shipped_ft", "--ft-episodes", "2"]
    r = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                       timeout=1200)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    for m in ("random", "informed"):
        x = s["methods"][m]["payload_0"]
        assert x["improvement_x"] == pytest.approx(x["baseline_sum_error_1e-2rad"] / x["sum_error_1e-2rad"]["mean"])
        assert len(s["methods"][m]["trajectories_to_2x"]) == 1
        mi = x["mean_inference"]  # --mean-inference: the Beta mean as the action, same baseline
        assert mi["improvement_x"] == pytest.approx(x["baseline_sum_error_1e-2rad"] / mi["sum_error_1e-2rad"]["mean"])
        assert 0.0 <= mi["smoothness"]["fraction_at_bound"] <= 1.0
        assert x["vel_error_sum_rad_s"] > 0
    # the PI baselines: the tuned gains of the committed results, a column in every table and summary.json
    pis = s["pi_baselines"]
    assert set(pis) == {"pi_kp0.3_ki0.5", "pi_kp0.4_ki0.3"} and pis["pi_kp0.4_ki0.3"]["gains"] == {"kp": 0.4, "ki": 0.3}
    for m in ("random", "shipped", "shipped_ft"):
        x = s["methods"][m]["payload_0.9"]
        pi = pis["pi_kp0.3_ki0.5"]["payload_0.9"]["sum_error_1e-2rad"]["mean"]
        assert x["sum_error_over_pi"]["pi_kp0.3_ki0.5"] == pytest.approx(x["sum_error_1e-2rad"]["mean"] / pi)
        assert x["other_hidden_seed"]["hidden_seed"] == 1
    assert s["methods"]["shipped"]["payload_0"]["sum_error_1e-2rad"]["n_seeds"] == 1
    assert s["methods"]["shipped_ft"]["online_episodes"] == 2 and "trajectories_to_2x" not in s["methods"]["shipped"]
    # shipped_ft is the anchored fine-tune: its run's SAC config holds the pull toward the replay's actions
    ft_cfg = json.loads((work / "runs" / "shipped_ft_s0" / "summary.json").read_text())["config"]
    assert ft_cfg["sac"]["actor_bc_weight"] == 3000 and ft_cfg["sac"]["explore_concentration_scale"] == 100
    for f in ("tables.md", "fig3_tracking.png", "fig4_learning_curves.png"):
        assert (out / f).stat().st_size > 0
    md = (out / "tables.md").read_text()
    assert "Table I" in md and "B+SRCP+InformedInit" in md and "B+SRCP (Beta mean; beyond the paper)" in md and "position PD" in md and "velocity PD" in md
    assert "PI (k_p 0.4, k_i 0.3; tuned at 0, 0.9 kg)" in md and "B+shipped policy, anchored fine-tune" in md
    _exec_notebook(ROOT / "notebooks" / "reproduce_paper.ipynb", {"SRCP_RESULTS": str(out)})
    _exec_notebook(ROOT / "notebooks" / "baseline_eval.ipynb", {})
