"""What a new user hits on the command line: one-line errors instead of tracebacks, no folders left
by failed commands, help texts with defaults, checkpoints that fall back to the previous intact
one (online.py --resume, evaluate.py --policy), and the reproduction's output folder, reuse
records, progress lines and figure styling."""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from srcp_jax import mdp
from srcp_jax.agents import sac
from srcp_jax.training import checkpoint as ck
from srcp_jax.training import online

ROOT = Path(__file__).resolve().parents[1]
EXP = ROOT / "experiments"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))
# the smallest online.py invocation that gets past argument checking
TINY = ["--episodes", "1", "--eval-every", "0", "--eval-trajectories", "1", "--train-trajectories", "16",
        "--no-tqdm", "--no-robot-noise"]


def script(name: str) -> dict:
    """The script's functions (runpy: executed as a file, the way the CLI runs it)."""
    return runpy.run_path(str(EXP / name))


@pytest.fixture(scope="module")
def online_cli():
    return script("online.py")


@pytest.fixture(scope="module")
def evaluate_cli():
    return script("evaluate.py")


def run_main(main, argv, capsys):
    """(exit code, stdout, stderr, SystemExit message) of main(argv) run in this process."""
    code, msg = 0, ""
    try:
        main(argv)
    except SystemExit as e:
        code, msg = (e.code, "") if isinstance(e.code, int) or e.code is None else (1, str(e.code))
    out = capsys.readouterr()
    return code, out.out, out.err, msg


def last_line(text: str) -> str:
    return text.strip().splitlines()[-1] if text.strip() else ""


# ------------------------------------------------------------------------------------------------
# online.py: argument and input errors
# ------------------------------------------------------------------------------------------------


def test_learned_model_missing_is_one_line_and_leaves_no_folder(tmp_path):
    run = tmp_path / "new" / "run"
    r = subprocess.run([sys.executable, str(EXP / "online.py"), "--robot", "learned", "--learned-model",
                        str(tmp_path / "nonexistent"), "--run-dir", str(run)] + TINY,
                       cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0, r.stderr  # one line
    assert "--learned-model" in r.stderr and "nonexistent" in r.stderr and "config.json" in r.stderr
    assert not (tmp_path / "new").exists()


def test_init_checkpoint_implies_init_checkpoint(online_cli, tmp_path, capsys):
    """--init-checkpoint alone means --init checkpoint (it used to train from random init)."""
    run = tmp_path / "run"
    code, out, err, msg = run_main(online_cli["main"], ["--init-checkpoint", str(tmp_path / "nope"),
                                                        "--run-dir", str(run)] + TINY, capsys)
    assert code == 1 and "cannot load --init-checkpoint" in msg and "nope" in msg and "\n" not in msg
    assert not run.exists()
    code, out, err, msg = run_main(online_cli["main"], ["--init", "random", "--init-checkpoint", str(tmp_path),
                                                        "--run-dir", str(run)] + TINY, capsys)
    assert code == 2 and "--init random with --init-checkpoint" in last_line(err)
    assert not run.exists()


def test_unknown_override_lists_the_valid_keys(online_cli, tmp_path, capsys):
    code, out, err, msg = run_main(online_cli["main"], ["--override", "foo=1", "--run-dir", str(tmp_path / "r")]
                                   + TINY, capsys)
    line = last_line(err)
    assert code == 2 and "unknown key 'foo'" in line
    for key in ("online.{", "sac.{", "mdp.{", "discount", "eval_every", "omega"):
        assert key in line
    assert not (tmp_path / "r").exists()


def test_every_online_flag_has_help_and_defaults_are_shown(online_cli):
    ap = online_cli["build_parser"]()
    missing = [a.option_strings for a in ap._actions if not a.help]
    assert not missing
    text = " ".join(ap.format_help().split())  # unwrapped
    for shown in ("(default: 1000)", "(default: real)", "(default: fast)", "(default: data/trajectories)",
                  f"(default: {online.OnlineConfig().eval_every})"):
        assert shown in text
    assert "implies --init checkpoint" in text


@pytest.mark.parametrize("name", ["evaluate.py"])
def test_other_clis_show_defaults(name):
    r = subprocess.run([sys.executable, str(EXP / name), "--help"], cwd=ROOT, env=ENV, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "(default: " in r.stdout


# ------------------------------------------------------------------------------------------------
# Falling back to the previous intact checkpoint
# ------------------------------------------------------------------------------------------------


def _online_state(episode: int, seed: int = 0) -> online.OnlineState:
    cfg = sac.SACConfig()
    agent = sac.create_agent(jax.random.PRNGKey(episode), cfg)
    return online.OnlineState(agent=agent, acting_params=agent.actor_params, episode=episode, transitions=0,
                              updates=0, robot_time_s=0.0, eval_robot_time_s=0.0, wall_s=0.0, sac_cfg=cfg,
                              mdp_cfg=mdp.MDPConfig(), ocfg=online.OnlineConfig(seed=seed), info={"init": "random"})


def _run_dir_with_damaged_latest(run: Path) -> None:
    """An online run directory after 2 episodes (checkpoints ep_000001 and ep_000002; the episode
    files hold no transitions) whose newest checkpoint's agent file is truncated."""
    (run / "episodes").mkdir(parents=True)
    for e in range(2):
        np.savez(run / "episodes" / f"ep_{e:06d}.npz", tr_reward=np.zeros(0, np.float32))
    for e in (1, 2):
        online.save_checkpoint(run, _online_state(e), keep=2)
    agent = run / "ckpt" / "ep_000002" / "agent.npz"
    agent.write_bytes(agent.read_bytes()[:100])


def test_load_newest_intact_skips_a_damaged_step(tmp_path):
    _run_dir_with_damaged_latest(tmp_path / "run")
    root = tmp_path / "run" / "ckpt"

    def load(step):
        with ck.step_as_directory(step) as d:
            return online.load_checkpoint(d)

    got = ck.load_newest_intact(root, load)
    assert got.value.episode == 1 and got.step.name == "ep_000001"
    assert [p.name for p, _ in got.skipped] == ["ep_000002"]
    assert str(root / "ep_000002") in got.skipped[0][1]  # the error names the real step, not a temporary
    (root / "ep_000001" / "state.json").write_text("{")  # both damaged: one error naming both
    with pytest.raises(ck.CheckpointError, match="no intact checkpoint.*ep_000002.*ep_000001"):
        ck.load_newest_intact(root, load)


def test_resume_falls_back_to_the_previous_intact_checkpoint(online_cli, tmp_path, capsys):
    run = tmp_path / "run"
    _run_dir_with_damaged_latest(run)
    code, out, err, msg = run_main(online_cli["main"], ["--run-dir", str(run), "--resume"] + TINY, capsys)
    assert code == 0, msg + err[-2000:]
    assert f"checkpoint {run / 'ckpt' / 'ep_000002'} is damaged" in out
    assert f"using the previous intact checkpoint {run / 'ckpt' / 'ep_000001'} (episode 1)" in out
    assert (run / "ckpt" / "latest").read_text().strip() == "ep_000001"
    assert (run / "ckpt" / "damaged-ep_000002").is_dir()  # kept for inspection, out of the loaders' way
    assert online.load_checkpoint(run).episode == 1
    assert json.loads((run / "summary.json").read_text())["episodes"] == 1


def test_resume_with_no_intact_checkpoint_is_one_line(online_cli, tmp_path, capsys):
    run = tmp_path / "run"
    _run_dir_with_damaged_latest(run)
    (run / "ckpt" / "ep_000001" / "agent.npz").write_bytes(b"garbage")
    code, out, err, msg = run_main(online_cli["main"], ["--run-dir", str(run), "--resume"] + TINY, capsys)
    assert code == 1 and msg.startswith("online.py: error: --resume: no intact checkpoint") and "\n" not in msg
    assert (run / "ckpt" / "latest").read_text().strip() == "ep_000002"  # nothing moved when nothing loads


def test_evaluate_policy_falls_back_to_the_previous_intact_checkpoint(evaluate_cli, tmp_path, capsys):
    run = tmp_path / "run"
    _run_dir_with_damaged_latest(run)
    agent, mdp_cfg, step = evaluate_cli["load_policy"](str(run / "ckpt"))
    out = capsys.readouterr().out
    assert step == run / "ckpt" / "ep_000001" and "ep_000002 is damaged" in out
    assert f"using checkpoint {step} (the previous intact one)" in out
    ref = _online_state(1).agent
    for a, b in zip(jax.tree.leaves(agent.actor_params), jax.tree.leaves(ref.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert evaluate_cli["load_policy"](str(run))[2] == step  # an online run directory works too
    assert (run / "ckpt" / "latest").read_text().strip() == "ep_000002"  # evaluation changes nothing
    capsys.readouterr()
    code, out, err, msg = run_main(evaluate_cli["main"], ["--policy", str(tmp_path / "nope"), "--trajectories",
                                                          "test", "--n", "1", "--out", str(tmp_path / "ev")], capsys)
    assert code == 1 and "does not exist" in msg and not (tmp_path / "ev").exists()
