"""Distillation of ILC into a policy (srcp_jax.distill): ILC in the policy's action space on a fake
robot whose error is computed by hand, the tape's states, behaviour cloning of a known target, and
the CLI's refusals."""

from __future__ import annotations

import os
import runpy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import distill
from srcp_jax import ilc
from srcp_jax import mdp
from srcp_jax.agents import sac
from srcp_jax.real_robot import Reading

Q0 = bf.NEUTRAL_Q.copy()
SAG = 0.01  # rad, below every joint's a_max,q (0.0356 rad)


class SagRobot:
    """The reading after a command is the commanded point plus a constant SAG on every joint."""

    def reset(self, q0):
        return Reading(np.asarray(q0, float).copy(), np.zeros(7))

    def step(self, q_f, qd_f):
        return Reading(np.asarray(q_f, float) + SAG, np.zeros(7))


MDP = mdp.MDPConfig(correct_velocity=False, use_filter=False)


def test_tape_of_half_sends_the_reference_and_records_one_state_per_step():
    T = 6
    q, qd = np.tile(Q0, (T, 1)), np.zeros((T, 7))
    tape = distill.TapeCorrector(MDP, np.full((T - 1, 7), 0.5))
    from srcp_jax import evaluation as ev

    log = ev.run_reference(SagRobot(), q, qd, tape)
    np.testing.assert_allclose(log.q_cmd, q, atol=1e-6)  # u = 0.5 is zero correction
    np.testing.assert_allclose(log.q_obs[1:] - q[1:], SAG, atol=1e-6)
    assert len(tape.obs) == T - 1 and tape.obs[0].shape == (112,)


def test_ilc_tape_halves_a_constant_sag_each_iteration():
    # no filter, lead 0, L = 0.5: e_k(t) = -SAG * 0.5^k on every joint and point, so the Σ error of
    # execution k is 7 * SAG * 0.5^k = 0.07, 0.035, 0.0175, 0.00875 rad.
    T = 8
    q, qd = np.tile(Q0, (T, 1)), np.zeros((T, 7))
    cfg = ilc.ILCConfig(iterations=3, gain_q=0.5, lead=0, q_cutoff_hz=None)
    u, tape, log, sums = distill.ilc_tape(MDP, SagRobot, q, qd, cfg)
    np.testing.assert_allclose(sums, [0.07, 0.035, 0.0175, 0.00875], rtol=1e-4)
    # the tape of the scored execution: d = -SAG (1 - 0.5^3) = -0.00875 rad, u = (d / a_max + 1) / 2
    am = np.asarray(mdp.a_max(MDP))[:7]
    np.testing.assert_allclose(u, np.broadcast_to((-0.00875 / am + 1) / 2, u.shape), rtol=1e-4)
    assert len(tape.obs) == T - 1


def test_tape_from_correction_maps_the_bound_to_the_ends():
    b = distill.policy_bound(MDP)
    u = distill.tape_from_correction(MDP, np.stack([b, -b, 0 * b, 2 * b]))
    np.testing.assert_allclose(u, [[1.0] * 7, [0.0] * 7, [0.5] * 7, [1.0] * 7])
    half = mdp.MDPConfig(correct_velocity=False, base_kp=0.4, base_ki=0.3, residual_scale=0.5)
    np.testing.assert_allclose(distill.policy_bound(half), 0.5 * np.asarray(mdp.a_max(half))[:7], rtol=1e-6)


@pytest.mark.slow
def test_bc_learns_a_constant_action():
    cfg = sac.SACConfig(action_size=7, beta_param_scale=300.0)
    obs = jax.random.normal(jax.random.PRNGKey(0), (512, 112))
    target = jnp.array([0.3, 0.7, 0.5, 0.5, 0.2, 0.8, 0.6])
    u = jnp.broadcast_to(target, (512, 7))
    agent = sac.create_agent(jax.random.PRNGKey(1), cfg)
    params, losses = distill.bc_train(agent.actor_params, obs, u, sac_cfg=cfg,
                                      bc_cfg=distill.BCConfig(steps=1500, batch_size=128, lr=1e-3))
    assert float(losses[-50:].mean()) < float(losses[:50].mean())
    err = distill.mode_error(params, cfg, obs, u)
    assert float(jnp.max(err)) < 0.02


def test_bc_config_and_mdp_are_checked():
    with pytest.raises(ValueError, match="steps"):
        distill.BCConfig(steps=0)
    with pytest.raises(ValueError, match="correct_velocity"):
        distill.TapeCorrector(mdp.MDPConfig(), np.full((3, 7), 0.5))


def _cli(args):
    return runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "experiments", "distill_ilc.py"))["main"](args)


def test_cli_refuses_bad_input_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _cli(["--train-n", "3", "--holdout", "3", "--out", str(tmp_path)])
    assert "--holdout 3 must be below --train-n 3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cli(["--override", "mdp.correct_velocity=true", "--out", str(tmp_path)])
    assert "correct_velocity=false" in capsys.readouterr().err
    assert not os.listdir(tmp_path)


def test_teacher_data_of_other_settings_are_refused_not_overwritten(tmp_path):
    mod = runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "experiments", "distill_ilc.py"))
    path = str(tmp_path / "teacher.npz")
    data = {"episodes": [{"traj": 0, "payload_kg": 0.0, "n_steps": 2}], "obs": [np.zeros((2, 112))],
            "u": [np.full((2, 7), 0.5)]}
    mod["save_teacher"](path, data, {"hidden_seed": 0})
    again = mod["load_teacher"](path, {"hidden_seed": 0})
    assert again["episodes"] == data["episodes"] and again["obs"][0].shape == (2, 112)
    before = open(path, "rb").read()
    with pytest.raises(SystemExit, match="other settings"):
        mod["load_teacher"](path, {"hidden_seed": 1})
    assert open(path, "rb").read() == before


def test_student_states_records_one_state_per_sent_step():
    T = 6
    q, qd = np.tile(Q0, (T, 1)), np.zeros((T, 7))
    cfg = sac.SACConfig(action_size=7, beta_param_scale=300.0, actor_head_init="zeros")
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg)
    states, log = distill.student_states(agent.actor_params, cfg, MDP, SagRobot, q, qd)
    assert states.shape == (T - 1, 112)
    np.testing.assert_allclose(log.q_cmd, q, atol=1e-6)  # a zero head's mode is u = 0.5: no correction
    # the state's Δq block (scaled) holds the sag from the first reading on
    dq = states[:, mdp.OBS_SLICES["dp_o_t"]][:, :7]
    np.testing.assert_allclose(dq[1:], np.broadcast_to(SAG / (MDP.err_scale_mult * np.asarray(MDP.err_q_scale)), (T - 2, 7)).clip(-1, 1),
                               rtol=1e-4)


def _fake_run(mod, d, episodes, dagger_trajs, settings, rows=2):
    """A distillation folder with `episodes` ((traj, payload) teacher episodes of `rows` states each,
    state value = traj) and one DAgger round of `rows` states per trajectory in `dagger_trajs`."""
    os.makedirs(d, exist_ok=True)
    data = {"episodes": [{"traj": t, "payload_kg": kg, "n_steps": rows} for t, kg in episodes],
            "obs": [np.full((rows, 112), t, np.float32) for t, _ in episodes],
            "u": [np.full((rows, 7), 0.5, np.float32) for _ in episodes]}
    mod["save_teacher"](os.path.join(d, "teacher.npz"), data, settings)
    rnd = (np.full((rows * len(dagger_trajs), 112), -1, np.float32), np.full((rows * len(dagger_trajs), 7), 0.5, np.float32))
    mod["save_rounds"](os.path.join(d, "dagger.npz"), [rnd],
                       {**settings, "episodes": [[t, 0.0] for t in dagger_trajs]})


def test_pool_adds_the_missing_teacher_episodes_and_all_dagger_rounds(tmp_path):
    mod = runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "experiments", "distill_ilc.py"))
    s = {"hidden_seed": 0}
    # the pooled run taught trajectories 0 and 1 at 0 kg and 1 at 0.9 kg; this run already has (0, 0 kg)
    # and trajectory 3, which this run holds out (fitted: 0-2)
    _fake_run(mod, tmp_path / "a", [(0, 0.0), (1, 0.0), (1, 0.9), (3, 0.0)], [0, 1], s)
    obs, u, rep = mod["load_pool"]([str(tmp_path / "a")], s, [(0, 0.0)], {0, 1, 2})
    # 2 teacher episodes of 2 states (values 1 and 1) and one round of 4 DAgger states (value -1)
    assert [o[:, 0].tolist() for o in obs] == [[1, 1], [1, 1], [-1, -1, -1, -1]]
    assert rep == [{"dir": str(tmp_path / "a"), "teacher_episodes_added": 2, "teacher_payloads_kg": [0.0, 0.9],
                    "dagger_rounds": 1, "dagger_transitions": 4}]


def test_pool_refuses_other_settings_held_out_trajectories_and_repeats_in_one_line(tmp_path):
    mod = runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "experiments", "distill_ilc.py"))
    a = str(tmp_path / "a")
    _fake_run(mod, a, [(0, 0.0)], [0, 5], {"hidden_seed": 0})
    before = open(tmp_path / "a" / "teacher.npz", "rb").read()
    for args, msg in [(([a], {"hidden_seed": 1}, [], {0, 1, 2}), "other settings"),
                      (([a], {"hidden_seed": 0}, [], {0, 1, 2}), "trajectory 5, which this run holds out"),
                      (([str(tmp_path / "missing")], {"hidden_seed": 0}, [], {0}), "no teacher.npz"),
                      (([a, a + "/"], {"hidden_seed": 0}, [], {0, 1, 2, 5}), "given twice"),
                      (([a], {"hidden_seed": 0}, [], {0, 1, 2, 5}, a), "--out itself")]:
        with pytest.raises(SystemExit) as e:
            mod["load_pool"](*args)
        assert msg in str(e.value) and "\n" not in str(e.value)
    assert open(tmp_path / "a" / "teacher.npz", "rb").read() == before


def test_a_bad_pool_is_refused_before_the_teacher_runs(tmp_path, capsys):
    out = tmp_path / "d"
    with pytest.raises(SystemExit):
        _cli(["--train-n", "3", "--holdout", "1", "--pool", str(tmp_path / "missing"), "--out", str(out)])
    assert not out.exists()


def test_segments_read_each_array_of_the_file_once():
    # an npz file reads the whole array again on every z[key]; 3 segments must cost 2 reads, not 6
    mod = runpy.run_path(os.path.join(os.path.dirname(__file__), "..", "experiments", "distill_ilc.py"))
    reads = []

    class Counting(dict):
        def __getitem__(self, k):
            reads.append(k)
            return dict.__getitem__(self, k)

    z = Counting(obs=np.arange(6.0)[:, None], u=np.arange(6.0)[:, None])
    obs, u = mod["_segments"](z, [1, 2, 3])
    assert [o[:, 0].tolist() for o in obs] == [[0.0], [1.0, 2.0], [3.0, 4.0, 5.0]]
    assert sorted(reads) == ["obs", "u"]
