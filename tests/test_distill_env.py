"""ILC distillation in a vectorised env (srcp_jax/distill_env.py) on the toy env, whose error the
test computes by hand, and its CLI (experiments/distill_ilc_mjx.py) on the toy env."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import distill_env as de
from srcp_jax import ilc
from srcp_jax import mdp
from srcp_jax.agents import sac
from srcp_jax.envs.toy_env import ToyDynamicsConfig, ToyEnv, toy_bank

MDP = mdp.MDPConfig(correct_velocity=False, use_filter=False)
# lag 1: the joint reaches the commanded point plus the offset b in one step (no lag, no feed-forward
# term), so the reading at point t+1 is q_ref(t+1) + d(t) + b exactly.
EXACT = ToyDynamicsConfig(lag=(1.0,) * 7)


def test_masked_q_filter_is_ilc_q_filter_on_the_first_n_rows():
    x = np.random.default_rng(0).normal(size=(20, 3))
    a = ilc.q_filter_alpha(4.0)
    for n in (20, 13, 2):
        got = np.asarray(de.masked_q_filter(jnp.asarray(x), n, a))[:n]
        np.testing.assert_allclose(got, ilc.q_filter(x[:n], 4.0), atol=1e-6)


def test_ilc_tapes_halve_a_constant_offset_each_iteration():
    # lead 0, L = 0.5, no filters: e_k(t) = -b 0.5^k at every point, so the Σ error of execution k
    # is Σ_j |b_j| 0.5^k = 0.081, 0.0405, 0.02025, 0.010125 rad (|b| = 0.012 + 0.018 + ... = 0.081).
    env = ToyEnv(*toy_bank(3, 0), mdp_cfg=MDP, dynamics=EXACT)
    cfg = ilc.ILCConfig(iterations=3, gain_q=0.5, lead=0, q_cutoff_hz=None)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    u, res, sums = de.ilc_tapes(env, keys, np.arange(3), cfg)
    expect = 0.081 * 0.5 ** np.arange(4)
    np.testing.assert_allclose(sums, np.broadcast_to(expect[:, None], (4, 3)), rtol=1e-4)
    # the scored tape: d = -b (1 - 0.5^3), u = (d / a_max + 1) / 2, on every step that was sent
    b = np.asarray(EXACT.steady_offset)
    am = np.asarray(mdp.a_max(MDP))[:7]
    alive = np.asarray(res["alive"])
    assert alive.sum(axis=1).tolist() == (np.asarray(env.bank_len) - 1).tolist()
    np.testing.assert_allclose(np.asarray(u)[alive], np.broadcast_to((-b * 0.875 / am + 1) / 2, (alive.sum(), 7)),
                               rtol=1e-4)
    obs, uu = de.masked_pairs(res, u)
    assert obs.shape == (alive.sum(), mdp.OBS_SIZE) and uu.shape == (alive.sum(), 7)


def test_a_policy_run_replayed_as_a_tape_is_the_same_execution():
    env = ToyEnv(*toy_bank(4, 0), mdp_cfg=MDP, dynamics=ToyDynamicsConfig(encoder_noise_q=1e-4))
    cfg = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    params = sac.create_agent(jax.random.PRNGKey(1), cfg).actor_params
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    a = de.run_episodes(env, keys, keys, np.arange(4), actor_params=params, sac_cfg=cfg)
    b = de.run_episodes(env, keys, keys, np.arange(4), tape=a["u"])
    np.testing.assert_allclose(np.asarray(b["sum_err"]), np.asarray(a["sum_err"]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(b["obs"]), np.asarray(a["obs"]), atol=1e-6)
    with pytest.raises(ValueError, match="exactly one"):
        de.run_episodes(env, keys, keys, np.arange(4))


def test_reservoir_keeps_a_uniform_sample_of_every_row_seen():
    # 1000 rows through 100 slots in blocks of 50: each row is stored with probability 100/1000
    C, N, B, seeds = 100, 1000, 50, 400
    counts = np.zeros(N)
    for seed in range(seeds):
        buf = np.arange(C)  # the first C rows fill the slots
        for seen in range(C, N, B):
            rows, slots = de.reservoir_slots(seen, B, C, seed)
            assert len(np.unique(slots)) == len(slots) and slots.max(initial=0) < C
            buf[slots] = seen + rows
        counts[buf] += 1
    p = counts / seeds
    for part in (p[:100], p[100:550], p[550:]):  # early, middle and late rows alike
        assert abs(part.mean() - 0.1) < 0.01
    # the same (seed, seen) draws the same slots; a slot drawn twice goes to the later row
    a, b = de.reservoir_slots(5, 2000, 3, 7), de.reservoir_slots(5, 2000, 3, 7)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and sorted(a[1]) == [0, 1, 2]
    t = 5 + np.arange(2000)
    s = np.random.default_rng([7, 5]).integers(0, t + 1)
    assert all(a[0][a[1] == k][0] == np.nonzero(s == k)[0].max() for k in range(3))
    with pytest.raises(ValueError, match="below the capacity"):
        de.reservoir_slots(2, 4, 3, 0)


def test_length_batches_sort_by_length():
    got = de.length_batches(np.array([5, 3, 9, 3, 7]), 2)
    assert [g.tolist() for g in got] == [[1, 3], [0, 4], [2]]


def _main(argv):
    from experiments import distill_ilc_mjx

    distill_ilc_mjx.main(argv)


@pytest.mark.slow
def test_cli_on_the_toy_env_writes_a_loadable_policy_that_beats_the_baseline(tmp_path):
    out = tmp_path / "d"
    _main(["--env", "toy", "--train-n", "16", "--episodes", "16", "--batch", "8", "--dagger-rounds", "1",
           "--round-bc-steps", "300", "--validation-n", "8", "--override", "bc.steps=600", "--out", str(out)])
    rep = json.loads((out / "distill.json").read_text())
    it = rep["teacher"]["sum_error_per_iteration"]
    assert it[-1] < 0.2 * it[0]  # ILC removes most of the toy's offset error
    assert rep["final"]["validation_sum_error"] < rep["validation_baseline"]["sum_error"]
    from srcp_jax import policy

    corr = policy.ReferenceCorrector.load(str(out / "ckpt"))
    assert corr.mdp_cfg.correct_velocity is False
    # the best clone on validation is kept next to the last one, and is the lowest score seen
    scores = [r["validation_sum_error"] for r in rep["rounds"]] + [rep["final"]["validation_sum_error"]]
    assert rep["best"]["validation_sum_error"] == min(scores)
    assert rep["best"]["stage"] == (["round 0 clone", "final clone"][int(np.argmin(scores))])
    policy.ReferenceCorrector.load(str(out / "best" / "ckpt"))


def test_cli_refuses_an_out_that_holds_a_distillation(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    (out / "distill.json").write_text("{}")
    with pytest.raises(SystemExit):
        _main(["--env", "toy", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert "already holds a distillation" in err and "\n" not in err
    assert sorted(p.name for p in out.iterdir()) == ["distill.json"] and (out / "distill.json").read_text() == "{}"


@pytest.mark.parametrize("argv, msg", [
    (["--env", "toy", "--override", "env.payload_kg=0,1"], "apply to --env mjx only"),
    (["--env", "toy", "--override", "mdp.correct_velocity=true"], "correct_velocity=false"),
    (["--env", "toy", "--override", "bc.steps=0"], "positive int"),
])
def test_cli_refuses_bad_settings_in_one_line_and_writes_nothing(tmp_path, capsys, argv, msg):
    out = tmp_path / "d"
    with pytest.raises(SystemExit):
        _main([*argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert msg in err and "\n" not in err
    assert not os.path.exists(out)


TOY = ["--env", "toy", "--train-n", "16", "--episodes", "16", "--batch", "8", "--round-bc-steps", "300",
       "--validation-n", "8", "--override", "bc.steps=600"]


@pytest.mark.slow
def test_a_run_resumed_after_one_round_repeats_the_uninterrupted_run(tmp_path):
    # three rounds in one call, and one round then a --resume to three: the same data and seeds, so
    # the same validation curve, final score and final clone; the second call's rounds are 1 and 2.
    # The fits hold at most 1000 of the 710 teacher + 710 per round transitions: from round 0's
    # states on, reservoir sampling, which the resumed run repeats too.
    cap = ["--fit-capacity", "1000"]
    _main([*TOY, *cap, "--dagger-rounds", "3", "--out", str(tmp_path / "one")])
    _main([*TOY, *cap, "--dagger-rounds", "1", "--resumable", "--out", str(tmp_path / "two")])
    _main([*TOY, *cap, "--dagger-rounds", "3", "--resume", "--out", str(tmp_path / "two")])
    one, two = (json.loads((tmp_path / n / "distill.json").read_text()) for n in ("one", "two"))
    assert one["teacher"]["transitions"] == 710
    fits = [(r["fit_transitions"], r["seen_transitions"]) for r in one["rounds"] + [one["final"]]]
    assert fits == [(710, 710), (1000, 1420), (1000, 2130), (1000, 2840)]
    assert [(r["fit_transitions"], r["seen_transitions"]) for r in two["rounds"] + [two["final"]]] == fits
    assert [r["validation_sum_error"] for r in two["rounds"]] == [r["validation_sum_error"] for r in one["rounds"]]
    assert two["final"]["validation_sum_error"] == one["final"]["validation_sum_error"]
    assert [c["start_round"] for c in two["calls"]] == [0, 1]
    # the clock goes on from the first call's last record: round 1 comes after it
    assert two["calls"][1]["wall_s_at_start"] >= two["calls"][0]["call_wall_s"] - 1e-6
    assert two["rounds"][1]["wall_s"] > two["calls"][1]["wall_s_at_start"]
    assert sorted(os.listdir(tmp_path / "two" / "resume")) == ["round_0000.npz", "round_0001.npz", "round_0002.npz",
                                                               "settings.json", "teacher.npz"]
    from srcp_jax import policy

    a, b = (policy.ReferenceCorrector.load(str(tmp_path / n / "ckpt")) for n in ("one", "two"))
    for x, y in zip(jax.tree.leaves(a.actor_params), jax.tree.leaves(b.actor_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_refuses_an_out_without_resume_data_in_one_line(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    (out / "distill.json").write_text("{}")
    with pytest.raises(SystemExit):
        _main([*TOY, "--resume", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert "holds no resumable run" in err and "\n" not in err
    assert sorted(p.name for p in out.iterdir()) == ["distill.json"]


def test_resume_refuses_other_settings_naming_them_in_one_line(tmp_path, capsys):
    from experiments import distill_ilc_mjx

    out = tmp_path / "d"
    (out / "resume").mkdir(parents=True)
    (out / "distill.json").write_text("{}")
    (out / "resume" / "teacher.npz").write_bytes(b"")
    settings = distill_ilc_mjx._settings({"seed": 0, "episodes": 16, "argv": ["x"], "dagger_rounds": 1})
    assert settings == {"seed": 0, "episodes": 16}  # the round count and the command line may change
    (out / "resume" / "settings.json").write_text(json.dumps({**settings, "episodes": 32}))
    with pytest.raises(SystemExit):
        _main([*TOY, "--resume", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert "other settings" in err and "batch" in err and "episodes" in err and "\n" not in err


@pytest.mark.slow
def test_resume_redoes_a_round_whose_file_is_missing_and_clears_temporaries(tmp_path):
    # two rounds, then round 1's file lost and a killed write's temporary left: --resume to three
    # redoes round 1 from round 0's clone, so the curve is the uninterrupted one's
    _main([*TOY, "--dagger-rounds", "3", "--out", str(tmp_path / "one")])
    _main([*TOY, "--dagger-rounds", "2", "--resumable", "--out", str(tmp_path / "two")])
    res = tmp_path / "two" / "resume"
    os.remove(res / "round_0001.npz")
    (res / ".round_0001.npz.1.2.tmp.npz").write_bytes(b"partial")
    _main([*TOY, "--dagger-rounds", "3", "--resume", "--out", str(tmp_path / "two")])
    one, two = (json.loads((tmp_path / n / "distill.json").read_text()) for n in ("one", "two"))
    assert [r["validation_sum_error"] for r in two["rounds"]] == [r["validation_sum_error"] for r in one["rounds"]]
    assert [c["start_round"] for c in two["calls"]] == [0, 1]
    assert sorted(os.listdir(res)) == ["round_0000.npz", "round_0001.npz", "round_0002.npz", "settings.json",
                                       "teacher.npz"]
