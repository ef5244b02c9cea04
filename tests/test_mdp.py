"""Hand-checkable tests of the SRCP MDP (srcp_jax.mdp)."""

from __future__ import annotations

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srcp_jax import baxter_facts as bf
from srcp_jax import mdp

CFG = mdp.MDPConfig()
ALPHA = mdp.filter_alpha(CFG)
AMAX = np.asarray(mdp.a_max(CFG))

# Each function jitted once for the default config.
j_scale_action = jax.jit(functools.partial(mdp.scale_action, CFG))
j_filter_step = jax.jit(functools.partial(mdp.filter_step, CFG))
j_correct = jax.jit(functools.partial(mdp.correct_reference, CFG))
j_apply = jax.jit(functools.partial(mdp.apply_action, CFG))
j_make_obs = jax.jit(functools.partial(mdp.make_obs, CFG))
j_reward = jax.jit(functools.partial(mdp.reward, CFG))
j_kernel = jax.jit(mdp.kernel, static_argnums=1)
j_window = jax.jit(mdp.reference_window)
j_push = jax.jit(mdp.history_push)


def _scan_filter(cfg, xs):
    def body(y, x):
        y = mdp.filter_step(cfg, y, x)
        return y, y

    return jax.lax.scan(body, mdp.filter_init(cfg), xs)[1]


j_scan_filter = jax.jit(functools.partial(_scan_filter, CFG))


# ------------------------------------------------------------------------------ kernel


def test_kernel_values():
    assert float(j_kernel(0.0, 32.0)) == pytest.approx(1.0)
    for x, l in [(0.01, 32.0), (0.1, 7.0), (-0.05, 32.0), (0.5, 2.0)]:
        assert float(j_kernel(x, l)) == pytest.approx(1.0 / math.cosh(x * l), rel=1e-6)
    # 1/cosh(0.32) = 2 / (e^0.32 + e^-0.32) = 2 / (1.377128 + 0.726149) = 0.950898
    assert float(j_kernel(0.01, 32.0)) == pytest.approx(0.950898, abs=1e-6)
    big = float(j_kernel(1e4, 32.0))
    assert np.isfinite(big) and big == 0.0
    assert np.isfinite(float(j_kernel(-1e4, 7.0)))


# ------------------------------------------------------------------------------ action bounds


def test_a_max_numbers():
    # 0.95 * 1.5 * 0.05 / 2 = 0.035625 ; wrists 0.95 * 4.0 * 0.05 / 2 = 0.095 ; vel 0.95*2*0.05/2 = 0.0475
    np.testing.assert_allclose(AMAX[:4], 0.035625, rtol=1e-6)
    np.testing.assert_allclose(AMAX[4:7], 0.095, rtol=1e-6)
    np.testing.assert_allclose(AMAX[7:], 0.0475, rtol=1e-6)
    assert AMAX.shape == (mdp.ACTION_SIZE,)


def test_scale_action():
    np.testing.assert_allclose(j_scale_action(jnp.zeros(14)), -AMAX, rtol=1e-6)
    np.testing.assert_allclose(j_scale_action(jnp.ones(14)), AMAX, rtol=1e-6)
    np.testing.assert_allclose(j_scale_action(jnp.full(14, 0.5)), 0.0, atol=1e-9)
    np.testing.assert_allclose(j_scale_action(jnp.full(14, 0.75)), 0.5 * AMAX, rtol=1e-6)
    # out of range -> clipped; NaN -> zero correction
    u = jnp.array([2.0, -1.0, np.nan] + [0.5] * 11)
    a = np.asarray(j_scale_action(u))
    assert np.all(np.isfinite(a))
    np.testing.assert_allclose(a[:3], [AMAX[0], -AMAX[1], 0.0], atol=1e-9)
    u_clean, had_nan = mdp.sanitize(u)
    assert bool(had_nan) and float(u_clean[2]) == 0.5
    assert not bool(mdp.sanitize(jnp.full(14, 0.3))[1])


def test_critic_action():
    np.testing.assert_allclose(mdp.critic_action(jnp.array([0.0, 0.5, 1.0, 0.25])), [-1.0, 0.0, 1.0, -0.5])


# ------------------------------------------------------------------------------ filter


def test_filter_alpha_closed_form():
    # c = cos(2*pi*4*0.05) = cos(0.4 pi) = 0.309017; alpha = c - 1 + sqrt(c^2 - 4c + 3) = 0.672624
    c = math.cos(0.4 * math.pi)
    assert c == pytest.approx(0.309017, abs=1e-6)
    assert ALPHA == pytest.approx(c - 1 + math.sqrt(c * c - 4 * c + 3), rel=1e-12)
    assert ALPHA == pytest.approx(0.672624, abs=1e-6)
    w = 0.4 * math.pi
    h = ALPHA / (1 - (1 - ALPHA) * complex(math.cos(w), -math.sin(w)))
    assert abs(h) == pytest.approx(1 / math.sqrt(2), rel=1e-12)


def test_filter_gain_at_cutoff_from_recursion():
    # Sinusoid at 4 Hz sampled at 20 Hz: period 5 samples. Fit amplitude over the last 40 periods.
    n = np.arange(400)
    w = 2 * np.pi * 4.0 * 0.05
    amp = 0.9 * AMAX
    xs = amp[None, :] * np.sin(w * n)[:, None]
    ys = np.asarray(j_scan_filter(jnp.asarray(xs)), dtype=np.float64)[200:]
    s, c = np.sin(w * n[200:]), np.cos(w * n[200:])
    a_s = 2 * np.mean(ys * s[:, None], axis=0)
    a_c = 2 * np.mean(ys * c[:, None], axis=0)
    gain = np.hypot(a_s, a_c) / amp
    np.testing.assert_allclose(gain, 1 / np.sqrt(2), rtol=1e-4)
    # DC gain 1
    ys_dc = np.asarray(j_scan_filter(jnp.tile(0.5 * AMAX, (200, 1))))
    np.testing.assert_allclose(ys_dc[-1], 0.5 * AMAX, rtol=1e-5)


def test_filter_step_response():
    ys = np.asarray(j_scan_filter(jnp.tile(AMAX, (10, 1))), dtype=np.float64)
    nn = np.arange(1, 11)[:, None]
    np.testing.assert_allclose(ys, AMAX * (1 - (1 - ALPHA) ** nn), rtol=1e-5)
    assert np.all(np.diff(ys, axis=0) >= 0)
    # first step by hand: alpha * a_max_q = 0.672624 * 0.035625 = 0.023962
    assert ys[0, 0] == pytest.approx(0.023962, abs=1e-6)


def test_filter_never_exceeds_bound_bang_bang():
    rng = np.random.default_rng(0)
    signs = rng.choice([-1.0, 1.0], size=(1000, 14))
    # feed beyond-bound inputs as well: the clip must still hold
    xs = signs * AMAX * rng.choice([1.0, 1.5], size=(1000, 14))
    ys = np.asarray(j_scan_filter(jnp.asarray(xs)))
    assert np.all(np.abs(ys) <= AMAX + 1e-12)


def test_filter_off_is_identity():
    cfg = mdp.MDPConfig(use_filter=False)
    x = jnp.asarray(0.3 * AMAX)
    np.testing.assert_allclose(mdp.filter_step(cfg, mdp.filter_init(cfg), x), x)
    np.testing.assert_allclose(mdp.filter_step(cfg, mdp.filter_init(cfg), 2 * x / 0.3), AMAX, rtol=1e-6)


# ------------------------------------------------------------------------------ corrected reference


def test_correct_reference_hand_values():
    # per joint: (q_r, a_q, qf_prev, expected q_f) and (qd_r, a_v, qdf_prev, expected qd_f)
    # dq_max = qd_lim*dt = 0.075 (S0-E1), 0.2 (wrists); dv_max = qdd_lim*dt = 0.1
    pos = [
        (0.2, 0.01, 0.19, 0.21),  # s0: nothing binds
        (1.047, 0.03, 1.0, 1.047),  # s1: upper joint limit 1.047
        (0.5, 0.03, 0.4, 0.475),  # e0: FD velocity 0.4 + 0.075
        (-0.04, -0.03, -0.03, -0.05),  # e1: lower joint limit -0.05
        (1.0, 0.09, 0.85, 1.05),  # w0: FD velocity 0.85 + 0.2
        (0.0, -0.05, 0.2, 0.0),  # w1: FD velocity 0.2 - 0.2 (negative direction)
        (0.0, 0.0, 0.0, 0.0),  # w2: nothing
    ]
    vel = [
        (0.3, 0.02, 0.3, 0.32),  # nothing
        (-0.2, -0.04, -0.2, -0.24),  # nothing
        (1.49, 0.04, 1.45, 1.5),  # velocity limit 1.5
        (1.4, 0.0475, 1.2, 1.3),  # FD acceleration 1.2 + 0.1
        (-3.98, -0.04, -3.95, -4.0),  # wrist velocity limit -4
        (0.0, -0.0475, 0.1, 0.0),  # FD acceleration 0.1 - 0.1
        (0.0, 0.0, 0.0, 0.0),
    ]
    p, v = np.array(pos), np.array(vel)
    a = jnp.asarray(np.concatenate([p[:, 1], v[:, 1]]))
    q_f, qd_f, info = j_correct(
        jnp.asarray(p[:, 0]), jnp.asarray(v[:, 0]), a, jnp.asarray(p[:, 2]), jnp.asarray(v[:, 2])
    )
    np.testing.assert_allclose(q_f, p[:, 3], atol=1e-6)
    np.testing.assert_allclose(qd_f, v[:, 3], atol=1e-6)
    np.testing.assert_array_equal(info["clipped_q"], [False, True, True, True, True, True, False])
    np.testing.assert_array_equal(info["clipped_v"], [False, False, True, True, True, True, False])
    np.testing.assert_allclose(info["a_effective"][:7], p[:, 3] - p[:, 0], atol=1e-6)


def test_corrected_reference_never_leaves_bounds():
    """Aggressive reference near and beyond the limits, bang-bang actions: every corrected point
    respects joint, velocity and both finite-difference limits."""
    T = 300
    t = np.arange(T + 1) * CFG.dt
    lo, hi = bf.Q_LOWER, bf.Q_UPPER
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    q_ref = mid + 1.05 * half * np.sin(2.0 * t[:, None] + np.arange(7))
    qd_ref = 1.05 * half * 2.0 * np.cos(2.0 * t[:, None] + np.arange(7))
    us = np.random.default_rng(1).choice([0.0, 1.0], size=(T, 14))
    carry0 = mdp.carry_init(CFG, jnp.asarray(q_ref[0]), jnp.asarray(qd_ref[0]))

    def body(carry, x):
        u, qr, qdr = x
        carry, q_f, qd_f, a_app, info = mdp.apply_action(CFG, carry, u, qr, qdr)
        return carry, (q_f, qd_f, a_app)

    xs = (jnp.asarray(us), jnp.asarray(q_ref[1:]), jnp.asarray(qd_ref[1:]))
    _, (qf, qdf, aa) = jax.jit(lambda c, x: jax.lax.scan(body, c, x))(carry0, xs)
    qf = np.concatenate([np.asarray(carry0.qf_prev)[None], np.asarray(qf)])
    qdf = np.concatenate([np.asarray(carry0.qdf_prev)[None], np.asarray(qdf)])
    eps = 1e-5
    assert np.all(qf >= lo - eps) and np.all(qf <= hi + eps)
    assert np.all(np.abs(qdf) <= bf.QD_LIMIT + eps)
    assert np.all(np.abs(np.diff(qf, axis=0)) <= bf.QD_LIMIT * CFG.dt + eps)
    assert np.all(np.abs(np.diff(qdf, axis=0)) <= bf.QDD_LIMIT * CFG.dt + eps)
    assert np.all(np.abs(np.asarray(aa)) <= AMAX + 1e-7)


def test_apply_action_chain():
    q_r = jnp.asarray(bf.NEUTRAL_Q)
    qd_r = jnp.zeros(7)
    carry = mdp.carry_init(CFG, q_r, qd_r)
    carry2, q_f, qd_f, a_app, info = j_apply(carry, jnp.ones(14), q_r, qd_r)
    np.testing.assert_allclose(a_app, ALPHA * AMAX, rtol=1e-6)  # first filter step from 0
    np.testing.assert_allclose(q_f, bf.NEUTRAL_Q + ALPHA * AMAX[:7], rtol=1e-6)
    np.testing.assert_allclose(qd_f, ALPHA * AMAX[7:], rtol=1e-6)
    np.testing.assert_allclose(carry2.y, a_app)
    np.testing.assert_allclose(carry2.qf_prev, q_f)
    assert not bool(info["nan_action"]) and not np.any(info["clipped_q"])
    # NaN policy output -> zero correction, flagged
    u = jnp.full(14, jnp.nan)
    _, q_f, qd_f, a_app, info = j_apply(carry, u, q_r, qd_r)
    assert bool(info["nan_action"])
    np.testing.assert_allclose(a_app, 0.0, atol=0)
    np.testing.assert_allclose(q_f, bf.NEUTRAL_Q, rtol=1e-6)
    # vmap over a batch of 3 envs equals one at a time
    bc = jax.tree.map(lambda x: jnp.stack([x] * 3), carry)
    us = jnp.asarray(np.random.default_rng(2).uniform(size=(3, 14)))
    out = jax.vmap(functools.partial(mdp.apply_action, CFG), in_axes=(0, 0, None, None))(bc, us, q_r, qd_r)
    for i in range(3):
        single = j_apply(carry, us[i], q_r, qd_r)
        np.testing.assert_allclose(out[1][i], single[1], rtol=1e-6)
        np.testing.assert_allclose(out[3][i], single[3], rtol=1e-6)


# ------------------------------------------------------------------------------ state


def _point_from_scaled(sq, sv):
    """Raw p = [q, qd] whose scaled value is sq (positions) and sv (velocities)."""
    lo, hi = bf.Q_LOWER, bf.Q_UPPER
    return np.concatenate([lo + (hi - lo) * (sq + 1) / 2, sv * bf.QD_LIMIT])


def test_obs_slices_layout():
    assert mdp.OBS_SIZE == 112 and mdp.ACTION_SIZE == 14
    names = list(mdp.OBS_SLICES)
    assert names == ["p_o_tm2", "a_tm2", "p_o_tm1", "a_tm1", "p_o_t", "dp_o_t", "p_r_tp1", "p_r_tp2"]
    assert mdp.OBS_SLICES["p_o_tm2"] == slice(0, 14) and mdp.OBS_SLICES["p_r_tp2"] == slice(98, 112)
    assert mdp.OBS_SLICES["dp_o_t"] == slice(70, 84)


def _layout_inputs():
    p_tm2 = _point_from_scaled(0.1, -0.1)
    p_tm1 = _point_from_scaled(0.2, -0.2)
    p_t = _point_from_scaled(0.3, -0.3)
    a_tm2 = 0.4 * AMAX
    a_tm1 = np.concatenate([0.5 * AMAX[:7], -0.5 * AMAX[7:]])
    err = np.concatenate([CFG.err_q_scale, CFG.err_v_scale])
    p_r_t = p_t - np.concatenate([0.6 * err[:7], -0.6 * err[7:]])  # Δ scaled: +0.6 (q), -0.6 (qd)
    p_r1 = _point_from_scaled(0.7, -0.7)
    p_r2 = _point_from_scaled(0.8, -0.8)
    h = mdp.history_init(jnp.asarray(_point_from_scaled(-0.9, 0.9)))  # junk, pushed out below
    h = j_push(h, jnp.asarray(p_tm2), jnp.full(14, 123.0))
    h = j_push(h, jnp.asarray(p_tm1), jnp.asarray(a_tm2))
    h = j_push(h, jnp.asarray(p_t), jnp.asarray(a_tm1))
    return h, jnp.asarray(p_r_t), jnp.asarray(p_r1), jnp.asarray(p_r2)


def test_state_layout_recognisable_values():
    h, p_r_t, p_r1, p_r2 = _layout_inputs()
    s = np.asarray(j_make_obs(h, p_r_t, p_r1, p_r2))
    assert s.shape == (112,)
    expect = {
        "p_o_tm2": (0.1, -0.1),
        "a_tm2": (0.4, 0.4),
        "p_o_tm1": (0.2, -0.2),
        "a_tm1": (0.5, -0.5),
        "p_o_t": (0.3, -0.3),
        "dp_o_t": (0.6, -0.6),
        "p_r_tp1": (0.7, -0.7),
        "p_r_tp2": (0.8, -0.8),
    }
    for name, (eq, ev) in expect.items():
        blk = s[mdp.OBS_SLICES[name]]
        np.testing.assert_allclose(blk[:7], eq, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(blk[7:], ev, atol=1e-5, err_msg=name)


def test_state_ablations_keep_size():
    h, p_r_t, p_r1, p_r2 = _layout_inputs()
    full = np.asarray(j_make_obs(h, p_r_t, p_r1, p_r2))
    s = np.asarray(mdp.make_obs(mdp.MDPConfig(include_history=False), h, p_r_t, p_r1, p_r2))
    assert s.shape == (112,)
    np.testing.assert_array_equal(s[:56], 0.0)
    np.testing.assert_allclose(s[56:], full[56:], atol=1e-7)
    s = np.asarray(mdp.make_obs(mdp.MDPConfig(include_delta=False), h, p_r_t, p_r1, p_r2))
    np.testing.assert_array_equal(s[70:84], 0.0)
    np.testing.assert_allclose(np.delete(s, np.s_[70:84]), np.delete(full, np.s_[70:84]), atol=1e-7)


def test_history_init_repeats_first_observation():
    p0 = jnp.asarray(_point_from_scaled(0.25, -0.5))
    h = mdp.history_init(p0)
    assert h.p_o.shape == (3, 14) and h.a.shape == (2, 14)
    s = np.asarray(j_make_obs(h, p0, p0, p0))
    for name in ("p_o_tm2", "p_o_tm1", "p_o_t", "p_r_tp1", "p_r_tp2"):
        np.testing.assert_allclose(s[mdp.OBS_SLICES[name]][:7], 0.25, atol=1e-5)
        np.testing.assert_allclose(s[mdp.OBS_SLICES[name]][7:], -0.5, atol=1e-5)
    np.testing.assert_array_equal(s[mdp.OBS_SLICES["a_tm2"]], 0.0)
    np.testing.assert_array_equal(s[mdp.OBS_SLICES["a_tm1"]], 0.0)
    np.testing.assert_allclose(s[mdp.OBS_SLICES["dp_o_t"]], 0.0, atol=1e-6)


def test_scaling_at_limits_and_clip():
    lo, hi, vl = bf.Q_LOWER, bf.Q_UPPER, bf.QD_LIMIT
    np.testing.assert_allclose(mdp.scale_point(CFG, np.concatenate([lo, -vl])), -1.0, atol=1e-6)
    np.testing.assert_allclose(mdp.scale_point(CFG, np.concatenate([hi, vl])), 1.0, atol=1e-6)
    np.testing.assert_allclose(mdp.scale_point(CFG, np.concatenate([(lo + hi) / 2, 0 * vl])), 0.0, atol=1e-6)
    # s1: lower -2.147, upper 1.047 -> q = 0 maps to 2*2.147/3.194 - 1 = 0.344396
    assert float(mdp.scale_point(CFG, np.zeros(14))[1]) == pytest.approx(0.344396, abs=1e-5)
    # beyond the limits -> clipped to ±obs_clip
    np.testing.assert_allclose(mdp.scale_point(CFG, np.concatenate([hi + 1, -2 * vl])), [1.0] * 7 + [-1.0] * 7)
    err = np.concatenate([CFG.err_q_scale, CFG.err_v_scale])
    np.testing.assert_allclose(mdp.scale_error(CFG, 0.5 * err), 0.5, atol=1e-6)
    np.testing.assert_allclose(mdp.scale_error(CFG, -3 * err), -1.0)
    np.testing.assert_allclose(mdp.scale_obs_action(CFG, -AMAX), -1.0, atol=1e-6)
    # obs_clip changes the saturation level
    np.testing.assert_allclose(mdp.scale_error(mdp.MDPConfig(obs_clip=2.0), 3 * err), 2.0)


def test_with_error_stats():
    cfg = CFG.with_error_stats(np.full(7, 0.01), np.full(7, 0.02), np.full(7, 0.1), np.full(7, 0.05))
    np.testing.assert_allclose(cfg.err_q_scale, 0.07)  # 0.01 + 3*0.02
    np.testing.assert_allclose(cfg.err_v_scale, 0.25)  # 0.1 + 3*0.05
    assert isinstance(cfg.err_q_scale, tuple)
    hash(cfg)


def test_reference_window_past_end():
    T_max, length = 8, 5
    q_ref = np.tile(np.arange(T_max)[:, None] * 0.01, (1, 7))
    qd_ref = np.tile(0.1 + np.arange(T_max)[:, None], (1, 7)).astype(float)
    q_ref[length:] = 99.0  # padding must never be read
    qd_ref[length:] = 99.0
    q_ref, qd_ref = jnp.asarray(q_ref), jnp.asarray(qd_ref)

    def check(p, q, v):
        np.testing.assert_allclose(p[:7], q, atol=1e-6)
        np.testing.assert_allclose(p[7:], v, atol=1e-6)

    p0, p1, p2 = j_window(q_ref, qd_ref, length, 2)
    check(p0, 0.02, 2.1), check(p1, 0.03, 3.1), check(p2, 0.04, 4.1)
    p0, p1, p2 = j_window(q_ref, qd_ref, length, 3)
    check(p0, 0.03, 3.1), check(p1, 0.04, 4.1), check(p2, 0.04, 0.0)
    p0, p1, p2 = j_window(q_ref, qd_ref, length, 4)
    check(p0, 0.04, 4.1), check(p1, 0.04, 0.0), check(p2, 0.04, 0.0)
    # vmappable over t
    ps = jax.vmap(mdp.reference_window, in_axes=(None, None, None, 0))(q_ref, qd_ref, length, jnp.arange(3, 6))
    np.testing.assert_allclose(ps[2][:, 7:], 0.0)


# ------------------------------------------------------------------------------ reward


def test_reward_zero_error_is_one():
    q = jnp.asarray(bf.NEUTRAL_Q)
    r, m = j_reward(q, jnp.zeros(7), q, jnp.zeros(7))
    assert float(r) == pytest.approx(1.0)
    assert float(m["e_q"]) == 0.0 and float(m["e_v"]) == 0.0


def test_reward_known_errors():
    q_r, qd_r = jnp.asarray(bf.NEUTRAL_Q), jnp.zeros(7)
    q_o = q_r + jnp.array([0.01, -0.01, 0, 0, 0, 0, 0])  # e_q = 0.02 -> K(0.02, 32) = 1/cosh(0.64)
    qd_o = qd_r + jnp.array([0, 0, 0, 0, 0.1, 0, 0])  # e_v = 0.1 -> K(0.1, 7) = 1/cosh(0.7)
    r, m = j_reward(q_o, qd_o, q_r, qd_r)
    # 0.75 / cosh(0.64) + 0.25 / cosh(0.7) = 0.75*0.825160 + 0.25*0.796705 = 0.818046
    assert float(r) == pytest.approx(0.75 / math.cosh(0.64) + 0.25 / math.cosh(0.7), rel=1e-5)
    assert float(r) == pytest.approx(0.818046, abs=2e-6)
    assert float(m["e_q"]) == pytest.approx(0.02, abs=1e-6)
    assert float(m["e_v"]) == pytest.approx(0.1, abs=1e-6)
    np.testing.assert_allclose(m["abs_err_q"], [0.01, 0.01, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(m["abs_err_v"], [0, 0, 0, 0, 0.1, 0, 0], atol=1e-6)


def test_reward_l2_and_action_cost():
    q_r, qd_r = jnp.zeros(7), jnp.zeros(7)
    q_o = jnp.array([0.03, 0.04, 0, 0, 0, 0, 0])  # L2 = 0.05, L1 = 0.07
    cfg = mdp.MDPConfig(reward_norm="l2")
    r, m = mdp.reward(cfg, q_o, qd_r, q_r, qd_r)
    assert float(m["e_q"]) == pytest.approx(0.05, abs=1e-6)
    assert float(r) == pytest.approx(0.75 / math.cosh(0.05 * 32) + 0.25, rel=1e-5)
    cfg = mdp.MDPConfig(action_cost=0.1)
    r, _ = mdp.reward(cfg, q_r, qd_r, q_r, qd_r, a_applied=0.5 * jnp.asarray(AMAX))
    assert float(r) == pytest.approx(1.0 - 0.1 * 0.5, rel=1e-6)
    with pytest.raises(ValueError, match="a_applied"):
        mdp.reward(cfg, q_r, qd_r, q_r, qd_r)


# ------------------------------------------------------------------------------ config


def test_config_defaults_from_facts():
    np.testing.assert_array_equal(CFG.q_lower, bf.Q_LOWER)
    np.testing.assert_array_equal(CFG.qd_limit, [1.5] * 4 + [4.0] * 3)
    np.testing.assert_array_equal(CFG.qdd_limit, [2.0] * 7)
    got = (CFG.dt, CFG.omega, CFG.l_q, CFG.l_v, CFG.a_max_factor, CFG.filter_cutoff_hz)
    assert got == (0.05, 0.75, 32.0, 7.0, 0.95, 4.0)


def test_config_round_trip_and_hash():
    d = json.loads(json.dumps(CFG.to_dict()))
    cfg2 = mdp.MDPConfig.from_dict(d)
    assert cfg2 == CFG and hash(cfg2) == hash(CFG)
    assert cfg2.config_hash() == CFG.config_hash()
    h = CFG.config_hash()
    assert len(h) == 12 and all(c in "0123456789abcdef" for c in h)
    # independent of key order
    assert mdp.MDPConfig.from_dict(dict(reversed(list(d.items())))).config_hash() == h
    assert mdp.MDPConfig(omega=0.5).config_hash() != h
    assert mdp.MDPConfig().config_hash() == h


def test_from_dict_key_errors():
    d = CFG.to_dict()
    with pytest.raises(ValueError, match="unknown MDPConfig fields.*bogus"):
        mdp.MDPConfig.from_dict({**d, "bogus": 1})
    d2 = dict(d)
    del d2["l_q"]
    with pytest.raises(ValueError, match="missing MDPConfig fields.*l_q"):
        mdp.MDPConfig.from_dict(d2)


def test_check_compatible_names_fields():
    CFG.check_compatible(mdp.MDPConfig())
    with pytest.raises(ValueError) as e:
        CFG.check_compatible(mdp.MDPConfig(omega=0.5, l_q=16.0))
    assert "omega" in str(e.value) and "l_q" in str(e.value) and "l_v" not in str(e.value)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(q_lower=(0.0,) * 6), "q_lower must have 7"),
        (dict(q_lower=tuple(bf.Q_UPPER), q_upper=tuple(bf.Q_LOWER)), "q_lower must be < q_upper"),
        (dict(qd_limit=(1.5,) * 6 + (-1.0,)), "qd_limit must be > 0"),
        (dict(err_v_scale=(0.0,) * 7), "err_v_scale must be > 0"),
        (dict(filter_cutoff_hz=10.0), "Nyquist"),
        (dict(dt=-0.05), "dt must be"),
        (dict(reward_norm="l3"), "reward_norm"),
        (dict(omega=1.5), "omega"),
        (dict(action_cost=-1.0), "action_cost"),
    ],
)
def test_bad_config_raises(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        mdp.MDPConfig(**kwargs)


def test_bad_config_types():
    with pytest.raises(TypeError, match="use_filter"):
        mdp.MDPConfig(use_filter=1)
    with pytest.raises(TypeError, match="omega"):
        mdp.MDPConfig(omega="0.7")


def test_one_step_compiles_once():
    """A full control step (apply -> push -> obs -> reward) fed its own outputs never retraces
    (no weakly typed or dtype-changing carry fields)."""
    traces = []

    @jax.jit
    def step(carry, hist, u, q_ref, qd_ref, t):
        traces.append(1)
        p_r_t, p_r1, p_r2 = mdp.reference_window(q_ref, qd_ref, q_ref.shape[0], t)
        carry, q_f, qd_f, a_app, _ = mdp.apply_action(CFG, carry, u, p_r1[:7], p_r1[7:])
        p_o_next = jnp.concatenate([q_f, qd_f])  # stand-in for the plant: perfect tracking of q_f
        hist = mdp.history_push(hist, p_o_next, a_app)
        r, _ = mdp.reward(CFG, q_f, qd_f, p_r1[:7], p_r1[7:])
        n1, n2, n3 = mdp.reference_window(q_ref, qd_ref, q_ref.shape[0], t + 1)
        return carry, hist, mdp.make_obs(CFG, hist, n1, n2, n3), r

    q_ref = jnp.tile(jnp.asarray(bf.NEUTRAL_Q), (6, 1))
    qd_ref = jnp.zeros((6, 7))
    carry = mdp.carry_init(CFG, q_ref[0], qd_ref[0])
    hist = mdp.history_init(jnp.concatenate([q_ref[0], qd_ref[0]]))
    for t in range(4):
        carry, hist, obs, r = step(carry, hist, jnp.full(14, 0.5), q_ref, qd_ref, jnp.int32(t))
        assert obs.shape == (112,) and float(r) == pytest.approx(1.0)
    assert len(traces) == 1
