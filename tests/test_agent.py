"""Tests for srcp_jax.agents: Beta policy distribution, its fast sampler and implicit gradient, and
the SAC update. Compiles are shared through module-level fixtures; batches stay small on CPU.

One file on purpose: the SAC agent's tests share module fixtures (configs, compiled updates).

Stated tolerances:
* samples: KS p-value > 1e-3 against scipy.stats.beta, mean and variance within 5 standard errors
  (N = 200k per case, fixed seeds);
* per-sample gamma gradient: relative error < 1e-3 against central finite differences of
  scipy.special.gammaincinv (the fitted correction is accurate to 4.1e-4; float32 adds the rest);
* expected gradients d E[f(x)] / d(alpha, beta): |estimate - reference| <= 4.5 SE + 1e-3 |reference|
  + 1e-5, with SE the Monte-Carlo standard error (N = 200k), the reference being the closed-form
  derivative of the mean and second moment, and for all f a deterministic quadrature of E[f]
  differentiated by central differences; jax.random.beta's own pathwise gradient agrees within
  4.5 combined SE;
* log-prob / entropy against scipy: 2e-5 relative + 2e-4 absolute (float32).
"""

from __future__ import annotations

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special, stats

from srcp_jax.agents import distributions as D
from srcp_jax.agents import sac
from srcp_jax.agents.replay import Transition, example_transition, replay_init, replay_insert

SMALL = dict(obs_size=6, action_size=3, actor_hidden_sizes=(16, 16), critic_hidden_sizes=(16, 16))
B = 128  # the paper's minibatch (OnlineConfig.batch_size)


def random_batch(rng, b, obs_size, action_size, lead=()):
    r = np.random.default_rng(rng)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return Transition(
        obs=f32(r.standard_normal(lead + (b, obs_size))),
        action_u=f32(r.random(lead + (b, action_size))),
        reward=f32(r.random(lead + (b,))),
        next_obs=f32(r.standard_normal(lead + (b, obs_size))),
        terminal=f32(r.random(lead + (b,)) < 0.1),
        truncated=f32(r.random(lead + (b,)) < 0.1),
    )


def tree_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ------------------------------------------------------------------------------------------------
# Beta formulas
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "alpha,beta,expected",
    [
        (3.0, 2.0, 2.0 / 3.0),  # interior: (a - 1) / (a + b - 2)
        (10.0, 10.0, 0.5),
        (0.5, 2.0, 0.0),  # alpha <= 1 < beta
        (1.0, 3.0, 0.0),
        (2.0, 0.5, 1.0),  # beta <= 1 < alpha
        (3.0, 1.0, 1.0),
        (0.5, 0.7, 0.0),  # both <= 1: the faster-growing bound
        (0.7, 0.5, 1.0),
        (1.0, 0.5, 1.0),
        (0.5, 1.0, 0.0),
        (0.5, 0.5, 0.5),  # tie
        (1.0, 1.0, 0.5),  # uniform
        (1e-4, 1e-4, 0.5),
    ],
)
def test_beta_mode_cases(alpha, beta, expected):
    mode = float(D.beta_mode(jnp.float32(alpha), jnp.float32(beta)))
    assert mode == pytest.approx(expected, abs=1e-6)
    if alpha > 1 and beta > 1:  # argmax of the scipy density
        grid = np.linspace(1e-4, 1 - 1e-4, 200001)
        assert mode == pytest.approx(grid[np.argmax(stats.beta(alpha, beta).pdf(grid))], abs=1e-4)
    elif alpha != beta:  # the mode bound carries the larger density near the bounds
        lo, hi = stats.beta(alpha, beta).pdf([1e-9, 1 - 1e-9])
        assert (lo > hi) == (expected == 0.0)


def test_log_prob_and_entropy_match_scipy():
    params = np.asarray([1e-3, 0.05, 0.3, 0.9, 1.0, 1.7, 4.0, 10.0, 30.0])
    a, b = [g.ravel() for g in np.meshgrid(params, params)]
    xs = np.asarray([1e-5, 0.01, 0.3, 0.5, 0.77, 0.99, 1 - 1e-5], np.float32).astype(np.float64)
    ref = stats.beta(a[None], b[None]).logpdf(xs[:, None])
    got = np.asarray(D.beta_log_prob(jnp.asarray(xs[:, None], jnp.float32), jnp.asarray(a[None], jnp.float32), jnp.asarray(b[None], jnp.float32)))
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=2e-4)
    ent = np.asarray(D.beta_entropy(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    np.testing.assert_allclose(ent, stats.beta(a, b).entropy(), rtol=2e-5, atol=2e-4)
    # Distribution object: sums over the action axis.
    dist = D.Beta(jnp.asarray(a[:5], jnp.float32), jnp.asarray(b[:5], jnp.float32))
    np.testing.assert_allclose(float(dist.log_prob(jnp.full((5,), 0.3))), stats.beta(a[:5], b[:5]).logpdf(0.3).sum(), rtol=1e-5)
    np.testing.assert_allclose(float(dist.entropy()), stats.beta(a[:5], b[:5]).entropy().sum(), rtol=1e-5, atol=1e-4)


def test_special_functions_match_scipy():
    x = np.concatenate([np.logspace(-4, 3, 3000), np.linspace(0.5, 12.0, 500)]).astype(np.float32)
    xd = x.astype(np.float64)
    xj = jnp.asarray(x)
    lg = np.asarray(D.lgamma_pos(xj))
    np.testing.assert_allclose(lg, special.gammaln(xd), rtol=4e-6, atol=5e-6)
    np.testing.assert_allclose(np.asarray(D.digamma_pos(xj)), special.digamma(xd), rtol=4e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(D.trigamma_pos(xj)), special.polygamma(1, xd), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.vmap(jax.grad(D.lgamma_pos))(xj)), special.digamma(xd), rtol=4e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# Sampler
# ------------------------------------------------------------------------------------------------

SAMPLE_CASES = [(0.3, 0.5), (0.5, 0.5), (0.5, 2.0), (1.0, 1.0), (2.0, 5.0), (5.0, 0.7), (10.0, 10.0), (0.1, 9.0)]
N_SAMPLES = 200_000


@pytest.fixture(scope="module")
def beta_sampler():
    return jax.jit(lambda k, a, b: D.sample_beta(k, a, b))


@pytest.mark.slow
@pytest.mark.parametrize("case", range(len(SAMPLE_CASES)))
def test_samples_match_scipy(beta_sampler, case):
    al, be = SAMPLE_CASES[case]
    x = np.asarray(beta_sampler(jax.random.PRNGKey(1000 + case), jnp.full((N_SAMPLES,), al), jnp.full((N_SAMPLES,), be)), np.float64)
    ref = stats.beta(al, be)
    assert stats.kstest(x, ref.cdf).pvalue > 1e-3
    mean, var = ref.mean(), ref.var()
    m4 = ref.expect(lambda t: (t - mean) ** 4)
    assert abs(x.mean() - mean) < 5 * np.sqrt(var / N_SAMPLES)
    assert abs(x.var() - var) < 5 * np.sqrt((m4 - var**2) / N_SAMPLES)


@pytest.mark.slow
def test_tiny_shapes_in_log_space(beta_sampler):
    """Shapes down to 1e-4: log G matches P(log G <= t) = P(a, e^t) (its small-z limit below e^-20)."""
    g = jax.jit(lambda k, a: D.sample_log_gamma(k, a))
    for i, a in enumerate([1e-4, 0.02]):
        t = np.asarray(g(jax.random.PRNGKey(i), jnp.full((N_SAMPLES,), a)), np.float64)
        assert np.all(np.isfinite(t))

        def cdf(t, a=a):
            small = np.exp(np.minimum(a * t - special.gammaln(a + 1.0), 0.0))
            return np.where(t < -20, small, special.gammainc(a, np.exp(np.maximum(t, -700.0))))

        assert stats.kstest(t, cdf).pvalue > 1e-3
    # Beta(1e-4, 1e-4) is nearly Bernoulli(1/2) on the bounds.
    x = np.asarray(beta_sampler(jax.random.PRNGKey(7), jnp.full((N_SAMPLES,), 1e-4), jnp.full((N_SAMPLES,), 1e-4)))
    assert np.all(np.isfinite(x)) and np.all((x >= 0) & (x <= 1))
    assert abs(x.mean() - 0.5) < 5 * 0.5 / np.sqrt(N_SAMPLES)


@pytest.mark.slow
def test_sampler_under_vmap_and_typed_keys():
    @jax.jit
    def run(keys, typed_key):
        a, b = jnp.full((5,), 0.5), jnp.full((5,), 2.0)
        return jax.vmap(lambda k: D.sample_beta(k, a, b))(keys), D.sample_beta(typed_key, a, b)

    x, y = run(jax.random.split(jax.random.PRNGKey(0), 3), jax.random.key(0))
    assert x.shape == (3, 5) and not np.allclose(x[0], x[1])
    assert y.shape == (5,) and bool(jnp.all((y >= 0) & (y <= 1)))


def test_random_words_are_jax_threefry():
    """The unrolled hash is bit-identical to jax's Threefry-2x32 primitive."""
    from jax.extend.random import threefry_2x32

    key = jax.random.PRNGKey(123)
    x = jnp.arange(2 * 1000, dtype=jnp.uint32)
    ref = np.asarray(threefry_2x32(key, x))
    y0, y1 = jax.jit(D._threefry2x32_unrolled)(key[0], key[1], x[:1000], x[1000:])
    np.testing.assert_array_equal(np.concatenate([np.asarray(y0), np.asarray(y1)]), ref)
    words = D.random_words(key, 3, (4, 5))
    assert len(words) == 3 and all(w.shape == (4, 5) and w.dtype == jnp.uint32 for w in words)
    assert len({int(w[0, 0]) for w in words}) == 3


# ------------------------------------------------------------------------------------------------
# Implicit gradient
# ------------------------------------------------------------------------------------------------


def _gamma_quantile(a, n):
    return np.where(n > 0, special.gammainccinv(a, stats.norm.sf(n)), special.gammaincinv(a, stats.norm.cdf(n)))


@pytest.mark.slow
def test_gamma_implicit_gradient_pointwise():
    r = np.random.default_rng(0)
    a = np.concatenate([1.0 + r.exponential(3.0, 6000), 1.0 + r.uniform(0, 0.3, 2000), r.uniform(20, 500, 1000)])
    n = r.uniform(-5.5, 5.5, a.shape)
    z = _gamma_quantile(a, n)
    h = 1e-5 * a
    ref = (_gamma_quantile(a + h, n) - _gamma_quantile(a - h, n)) / (2 * h) / z  # d log z / da
    got = np.asarray(jax.jit(D.gamma_dlogz_dshape)(jnp.asarray(a, jnp.float32), jnp.asarray(np.log(z), jnp.float32)))
    rel = np.abs(got / ref - 1)
    assert (z < 1).sum() > 100 and (z >= 1).sum() > 100  # both branches exercised
    assert rel.max() < 1e-3, rel.max()
    # Second reference: XLA's own (iterative) gamma gradient.
    jax_ref = np.asarray(jax.lax.random_gamma_grad(jnp.asarray(a, jnp.float32), jnp.asarray(z, jnp.float32))) / z
    assert np.max(np.abs(got / jax_ref - 1)) < 2e-3


def _quad_expectation(a, b, f):
    """E[f(x)], x ~ Beta(a, b), by quadrature in logit space (tames the endpoint singularities)."""
    g = lambda l: f(special.expit(l)) * np.exp(-a * np.logaddexp(0, -l) - b * np.logaddexp(0, l) - special.betaln(a, b))
    return integrate.quad(g, -np.inf, np.inf, limit=500, epsabs=1e-13, epsrel=1e-12)[0]


def _quad_grad(a, b, f, h=1e-5):
    return np.array(
        [
            (_quad_expectation(a + h, b, f) - _quad_expectation(a - h, b, f)) / (2 * h),
            (_quad_expectation(a, b + h, f) - _quad_expectation(a, b - h, f)) / (2 * h),
        ]
    )


GRAD_FNS = {
    "x": (lambda x: x, lambda x: x, lambda a, b: a / (a + b)),
    "x2": (lambda x: x * x, lambda x: x * x, lambda a, b: a * (a + 1) / ((a + b) * (a + b + 1))),
    "log": (lambda x: jnp.log(0.2 + x), lambda x: np.log(0.2 + x), None),
}
GRAD_CASES = [(0.3, 0.5), (0.5, 2.0), (1.0, 1.0), (2.0, 5.0), (5.0, 0.7), (9.0, 9.5)]


@pytest.fixture(scope="module")
def per_sample_grads():
    """Per-sample pathwise gradients d f(x_i) / d(alpha_i, beta_i) = f'(x_i) d x_i / d(alpha_i, beta_i)
    for every f in GRAD_FNS, from one sample (elementwise, so the gradient of sum(x) is per-sample)."""

    @jax.jit
    def grads(key, a, b):
        x, vjp = jax.vjp(lambda a, b: D.sample_beta(key, a, b), a, b)
        dx_da, dx_db = vjp(jnp.ones_like(x))
        out = {}
        for name, (fj, _, _) in GRAD_FNS.items():
            df = jax.vmap(jax.grad(fj))(x)
            out[name] = (df * dx_da, df * dx_db)
        # what the actor loss differentiates: log pi(u) at the (clipped) reparameterised sample
        dist_lp = lambda a, b: D.Beta(a, b).sample_and_log_prob(key)
        (u, lp), lp_vjp = jax.vjp(dist_lp, a[:, None], b[:, None])
        out["log_prob"] = (u[:, 0], lp, *lp_vjp((jnp.zeros_like(u), jnp.ones_like(lp))))
        return x, out

    return grads


@pytest.mark.slow
@pytest.mark.parametrize("case", range(len(GRAD_CASES)))
def test_expected_gradient_matches_references(per_sample_grads, case):
    al, be = GRAD_CASES[case]
    n = N_SAMPLES
    _, g = per_sample_grads(jax.random.PRNGKey(2000 + case), jnp.full((n,), al, jnp.float32), jnp.full((n,), be, jnp.float32))
    for name, (_, fn, closed) in GRAD_FNS.items():
        ga, gb = (np.asarray(v, np.float64) for v in g[name])
        est = np.array([ga.mean(), gb.mean()])
        se = np.array([ga.std(), gb.std()]) / np.sqrt(n)
        refs = [_quad_grad(al, be, fn)]
        if closed is not None:
            refs.append(np.asarray(jax.grad(lambda p: closed(p[0], p[1]))(jnp.asarray([al, be], jnp.float32)), np.float64))
            np.testing.assert_allclose(refs[0], refs[1], rtol=1e-4, atol=1e-7)  # the two references agree
        for ref in refs:
            tol = 4.5 * se + 1e-3 * np.abs(ref) + 1e-5
            assert np.all(np.abs(est - ref) <= tol), (name, est, ref, tol)


@pytest.mark.slow
def test_log_prob_finite_at_bounds_and_tiny_params(per_sample_grads):
    params = jnp.asarray([1e-4, 1e-3, 0.5, 1.0, 10.0], jnp.float32)
    a, b = [g.ravel() for g in jnp.meshgrid(params, params)]
    xs = jnp.asarray([0.0, 1.0, 1e-30, 1.0 - 1e-9, 0.5], jnp.float32)
    lp = jax.jit(D.beta_log_prob)(xs[:, None], a[None], b[None])
    lp_grads = jax.jit(jax.grad(lambda a, b: jnp.sum(D.beta_log_prob(xs[:, None], a[None], b[None])), (0, 1)))(a, b)
    entropy = jax.jit(D.beta_entropy)(a, b)
    # Samples (and log pi of them, and its gradient) at those parameters, 8000 per pair.
    reps = N_SAMPLES // a.size
    _, g = per_sample_grads(jax.random.PRNGKey(0), jnp.tile(a, reps), jnp.tile(b, reps))
    u, lp_u, d_lp_da, d_lp_db = g["log_prob"]
    for arr in (lp, *lp_grads, entropy, lp_u, d_lp_da, d_lp_db, *g["x"]):
        assert bool(jnp.all(jnp.isfinite(arr)))
    # Many samples land on (or beyond float32 resolution of) the bounds: clipped to [eps, 1 - eps].
    eps = np.float32(D.SAMPLE_EPS)
    assert float(jnp.min(u)) == eps and float(jnp.max(u)) == np.float32(1) - eps


@pytest.mark.slow
def test_expected_gradient_matches_jax_random_beta(per_sample_grads):
    """Our implicit gradient against jax.random.beta's pathwise gradient, f(x) = log(0.2 + x)."""
    n = 30_000
    f = lambda x: jnp.log(0.2 + x)
    theirs_fn = jax.jit(lambda key, a, b: jax.grad(lambda a, b: jnp.sum(f(jax.random.beta(key, a, b))), (0, 1))(a, b))
    for i, (al, be) in enumerate([(0.5, 2.0)]):
        _, g = per_sample_grads(jax.random.PRNGKey(i), jnp.full((N_SAMPLES,), al), jnp.full((N_SAMPLES,), be))
        theirs = theirs_fn(jax.random.PRNGKey(100 + i), jnp.full((n,), al), jnp.full((n,), be))
        for o, t in zip(g["log"], theirs):
            o, t = np.asarray(o, np.float64), np.asarray(t, np.float64)
            se = np.sqrt(o.var() / o.size + t.var() / t.size)
            assert abs(o.mean() - t.mean()) < 4.5 * se, (al, be, o.mean(), t.mean(), se)


def test_tanh_gaussian_distribution():
    loc = jnp.asarray([[-1.0, 0.0, 0.7]])
    scale = jnp.asarray([[0.5, 1.0, 0.2]])
    dist = D.TanhGaussianUnit(loc, scale)
    u, lp = dist.sample_and_log_prob(jax.random.PRNGKey(0))
    assert u.shape == (1, 3) and lp.shape == (1,)
    np.testing.assert_allclose(np.asarray(dist.log_prob(u)), np.asarray(lp), rtol=1e-4, atol=1e-4)
    # change of variables by hand: z = atanh(2u - 1), log p(u) = log N(z) - log |du/dz|
    uu = np.asarray(u, np.float64)[0]
    z = np.arctanh(2 * uu - 1)
    ref = stats.norm(np.asarray(loc[0]), np.asarray(scale[0])).logpdf(z) - np.log(0.5 * (1 - np.tanh(z) ** 2))
    np.testing.assert_allclose(float(lp[0]), ref.sum(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(dist.mode()), 0.5 * (np.tanh(np.asarray(loc)) + 1), rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# SAC
# ------------------------------------------------------------------------------------------------


def test_config_roundtrip_and_target_entropy():
    cfg = sac.SACConfig(policy="tanh_gaussian", actor_hidden_sizes=[32, 32], lr_period_updates=500)
    assert cfg.actor_hidden_sizes == (32, 32)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert sac.SACConfig.from_dict(d) == cfg
    with pytest.raises(ValueError):
        sac.SACConfig.from_dict({**d, "not_a_field": 1})
    with pytest.raises(ValueError):
        sac.SACConfig(policy="gaussian")
    default = sac.SACConfig()
    assert (default.obs_size, default.action_size, default.discount, default.reward_scale) == (112, 14, 0.85, 10.0)
    assert (default.target_update_period, default.tau) == (1000, 1.0)
    assert not hasattr(default, "batch_size")  # a loop field: OnlineConfig / PretrainConfig
    assert default.resolved_target_entropy() == pytest.approx(14 * stats.beta(5, 5).entropy(), rel=1e-9)
    assert sac.SACConfig(target_entropy=-3.0).resolved_target_entropy() == -3.0


def test_triangular_lr():
    cfg = sac.SACConfig(lr_period_updates=1000)
    lr = sac.triangular_lr(cfg)
    assert float(lr(0)) == pytest.approx(1e-4)
    assert float(lr(250)) == pytest.approx(2.5e-4)
    assert float(lr(500)) == pytest.approx(4e-4)
    assert float(lr(750)) == pytest.approx(2.5e-4)
    assert float(lr(1000)) == pytest.approx(1e-4)
    assert float(lr(1500)) == pytest.approx(4e-4)
    # The optimiser really uses it: Adam's first step is -lr * sign(grad).
    opt = sac.make_optimizer(cfg)
    p = jnp.zeros(())
    upd, _ = opt.update(jnp.ones(()), opt.init(p), p)
    assert float(upd) == pytest.approx(-1e-4, rel=1e-4)


def test_td_target_terminal_vs_truncated_by_hand():
    reward = jnp.asarray([0.5, 0.5, 0.5, 0.2])
    terminal = jnp.asarray([0.0, 1.0, 0.0, 0.0])
    next_q = jnp.asarray([2.0, 2.0, 2.0, -1.0])
    next_log_prob = jnp.asarray([-1.0, -1.0, -1.0, 3.0])
    y = sac.td_target(reward, terminal, next_q, next_log_prob, alpha=0.1, discount=0.85, reward_scale=10.0)
    # 10 * 0.5 + 0.85 * (2 + 0.1) = 6.785; terminal -> 5; truncated (row 3) bootstraps like row 1;
    # 10 * 0.2 + 0.85 * (-1 - 0.3) = 0.895
    np.testing.assert_allclose(np.asarray(y), [6.785, 5.0, 6.785, 0.895], rtol=1e-6)


@pytest.fixture(scope="module")
def paper_agent():
    """The paper-sized agent (compile time does not depend on the sizes; one config = one compile)."""
    return sac.create_agent(jax.random.PRNGKey(0), sac.SACConfig())


@pytest.mark.slow
def test_critic_loss_truncation_bootstraps_termination_does_not(paper_agent):
    cfg, ag = paper_agent.cfg, paper_agent
    batch = random_batch(1, B, cfg.obs_size, cfg.action_size)
    key = jax.random.PRNGKey(3)
    loss_fn = jax.jit(lambda batch: sac.critic_loss(ag.critic_params, ag.target_critic_params, ag.actor_params, 0.1, batch, key, cfg))
    zeros, ones = jnp.zeros_like(batch.reward), jnp.ones_like(batch.reward)
    base, aux0 = loss_fn(batch.replace(terminal=zeros, truncated=zeros))
    trunc, aux1 = loss_fn(batch.replace(terminal=zeros, truncated=ones))
    term, aux2 = loss_fn(batch.replace(terminal=ones, truncated=zeros))
    assert float(base) == float(trunc) and float(aux0["target_q_mean"]) == float(aux1["target_q_mean"])
    assert float(aux2["target_q_mean"]) == pytest.approx(10.0 * float(jnp.mean(batch.reward)), rel=1e-6)
    assert float(term) != float(base)


@pytest.fixture(scope="module")
def paper_update(paper_agent):
    cfg = paper_agent.cfg
    agent = sac.create_agent(jax.random.PRNGKey(42), cfg)
    batch = random_batch(0, B, cfg.obs_size, cfg.action_size)
    new_agent, metrics = sac.update(agent, batch)
    return agent, batch, new_agent, metrics


@pytest.mark.slow
def test_update_runs_changes_params_metrics_finite(paper_update):
    agent, batch, new_agent, metrics = paper_update
    chex.assert_trees_all_equal_shapes(agent, new_agent)
    for name in ("actor_params", "critic_params"):
        old, new = getattr(agent, name), getattr(new_agent, name)
        assert all(not bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new)))
    assert tree_equal(agent.target_critic_params, new_agent.target_critic_params)  # step 1: no target update
    assert float(new_agent.log_alpha) != float(agent.log_alpha)
    assert int(new_agent.step) == 1 and not np.array_equal(agent.rng, new_agent.rng)
    for k, v in metrics.items():
        assert np.isfinite(float(v)), k
    assert float(metrics["alpha"]) == pytest.approx(0.1, rel=1e-6)
    assert float(metrics["lr"]) == pytest.approx(1e-4)
    # The actor's samples are sensible: entropy near 14 * H(Beta(5, 5)) at initialisation.
    assert abs(float(metrics["entropy"]) - 14 * stats.beta(5, 5).entropy()) < 2.0


@pytest.mark.slow
def test_update_deterministic_under_seed(paper_update):
    agent, batch, new_agent, metrics = paper_update
    n_compiled = sac.update._cache_size()
    again_agent, again_metrics = sac.update(sac.create_agent(jax.random.PRNGKey(42), agent.cfg), batch)
    assert tree_equal(new_agent, again_agent)
    assert all(float(metrics[k]) == float(again_metrics[k]) for k in metrics)
    other, _ = sac.update(sac.create_agent(jax.random.PRNGKey(43), agent.cfg), batch)
    assert not tree_equal(new_agent.actor_params, other.actor_params)
    assert sac.update._cache_size() == n_compiled  # same config and dtypes: no recompilation


@pytest.mark.slow
def test_target_update_exactly_every_1000_updates(paper_agent):
    agent = paper_agent
    assert agent.cfg.target_update_period == 1000
    batch = random_batch(5, B, agent.cfg.obs_size, agent.cfg.action_size)
    init_target = agent.target_critic_params
    flags = []
    for i in range(1, 1002):
        agent, metrics = sac.update(agent, batch)
        flags.append(float(metrics["target_updated"]))
        if i == 999:
            assert tree_equal(agent.target_critic_params, init_target)
        if i == 1000:
            assert tree_equal(agent.target_critic_params, agent.critic_params)
            target_1000 = agent.target_critic_params
    assert tree_equal(agent.target_critic_params, target_1000)
    assert not tree_equal(agent.target_critic_params, agent.critic_params)
    assert [i + 1 for i, f in enumerate(flags) if f] == [1000]


@pytest.mark.slow
def test_update_many_matches_sequential_updates(paper_agent):
    cfg = paper_agent.cfg
    batches = random_batch(7, B, cfg.obs_size, cfg.action_size, lead=(2,))
    scanned, metrics = sac.update_many(paper_agent, batches)
    agent = paper_agent
    for i in range(2):
        agent, m = sac.update(agent, jax.tree.map(lambda x: x[i], batches))
    chex.assert_trees_all_close(scanned, agent, rtol=1e-5, atol=1e-6)
    assert metrics["critic_loss"].shape == (2,)
    np.testing.assert_allclose(float(metrics["critic_loss"][-1]), float(m["critic_loss"]), rtol=1e-5)


@pytest.mark.slow
def test_update_from_replay_and_vmap_over_seeds(paper_agent):
    """Minibatches drawn inside the scan; multi-seed training vmaps agents and buffers over seeds
    (checked by tracing, `jax.eval_shape`: a vmapped compile costs ~10 s on this CPU)."""
    cfg = paper_agent.cfg
    ex = example_transition(cfg.obs_size, cfg.action_size)
    buf = replay_insert(replay_init(256, ex), random_batch(9, 200, cfg.obs_size, cfg.action_size))
    agent, metrics = sac.update_from_replay(paper_agent, buf, num_updates=2, batch_size=B)
    assert int(agent.step) == 2 and metrics["critic_loss"].shape == (2,)
    assert bool(jnp.all(jnp.isfinite(metrics["critic_loss"])))
    assert not np.array_equal(metrics["critic_loss"][0], metrics["critic_loss"][1])

    def train(keys, data):
        agents = jax.vmap(lambda k: sac.create_agent(k, cfg))(keys)
        bufs = jax.vmap(lambda d: replay_insert(replay_init(256, ex), d))(data)
        return jax.vmap(lambda ag, b: sac.update_from_replay(ag, b, num_updates=2, batch_size=B))(agents, bufs)

    keys = jax.ShapeDtypeStruct((3, 2), jnp.uint32)
    data = jax.tree.map(lambda x: jax.ShapeDtypeStruct((3,) + x.shape, x.dtype), random_batch(9, 200, cfg.obs_size, cfg.action_size))
    agents, metrics = jax.eval_shape(train, keys, data)
    assert agents.step.shape == (3,) and metrics["critic_loss"].shape == (3, 2)
    assert agents.actor_params["Dense_0"]["kernel"].shape == (3, cfg.obs_size, 80)


@pytest.mark.slow
def test_tanh_gaussian_update_runs():
    cfg = sac.SACConfig(**SMALL, policy="tanh_gaussian")
    agent = sac.create_agent(jax.random.PRNGKey(0), cfg)
    agent, metrics = sac.update(agent, random_batch(2, 8, cfg.obs_size, cfg.action_size))
    assert all(np.isfinite(float(v)) for v in metrics.values())


@pytest.mark.slow
def test_act_sample_and_mode(paper_agent):
    cfg, ag = paper_agent.cfg, paper_agent
    obs = jnp.asarray(np.random.default_rng(0).standard_normal((5, cfg.obs_size)), jnp.float32)
    u = sac.act(ag.actor_params, obs, jax.random.PRNGKey(0), cfg=cfg)
    assert u.shape == (5, cfg.action_size)
    assert float(u.min()) >= D.SAMPLE_EPS and float(u.max()) <= 1 - D.SAMPLE_EPS
    mode = sac.act(ag, obs, None, deterministic=True)
    dist = sac.apply_policy(cfg, ag.actor_params, obs)
    np.testing.assert_allclose(np.asarray(mode), np.asarray(D.beta_mode(dist.alpha, dist.beta)))
    np.testing.assert_array_equal(np.asarray(sac.act(ag, obs, None, deterministic="mode")), np.asarray(mode))
    mean = sac.act(ag, obs, None, deterministic="mean")  # alpha / (alpha + beta)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(dist.alpha / (dist.alpha + dist.beta)), rtol=1e-6)
    with pytest.raises(ValueError, match="'mode' or 'mean'"):
        sac.act(ag, obs, None, deterministic="median")
    single = sac.act(ag, obs[0], None, deterministic=True)
    assert single.shape == (cfg.action_size,)
    np.testing.assert_allclose(np.asarray(single), np.asarray(mode[0]), rtol=1e-6)
    with pytest.raises(ValueError):
        sac.act(ag.actor_params, obs, jax.random.PRNGKey(1))
    # alpha comes from the first action_size outputs, beta from the rest
    first, second = sac._actor(cfg).apply({"params": ag.actor_params}, obs)
    np.testing.assert_allclose(np.asarray(dist.alpha), 10 * np.clip(np.asarray(jax.nn.sigmoid(first)), 1e-5, 1), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(dist.beta), 10 * np.clip(np.asarray(jax.nn.sigmoid(second)), 1e-5, 1), rtol=1e-6)
    # the same head applied to the concatenated 28 outputs (outputs [:14] -> alpha, [14:] -> beta)
    joint = D.beta_from_actor_output(jnp.concatenate([first, second], axis=-1))
    np.testing.assert_allclose(np.asarray(joint.beta), np.asarray(dist.beta))
    n_params = sum(x.size for x in jax.tree.leaves(ag.actor_params))
    assert n_params == (112 * 80 + 80) + (80 * 80 + 80) + (80 * 28 + 28)  # the paper's 112-80-80-28


@pytest.mark.slow
def test_agent_checkpoint_roundtrip(tmp_path, paper_agent):
    import orbax.checkpoint as ocp

    cfg = paper_agent.cfg
    agent, _ = sac.update(paper_agent, random_batch(3, B, cfg.obs_size, cfg.action_size))
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(tmp_path / "agent", agent)
    ckpt.wait_until_finished()
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    cfg2 = sac.SACConfig.from_dict(json.loads((tmp_path / "config.json").read_text()))
    template = sac.create_agent(jax.random.PRNGKey(99), cfg2)
    restored = ckpt.restore(tmp_path / "agent", jax.tree.map(ocp.utils.to_shape_dtype_struct, template))
    assert tree_equal(restored, agent) and restored.cfg == cfg
    batch = random_batch(4, B, cfg.obs_size, cfg.action_size)
    assert tree_equal(sac.update(restored, batch)[0], sac.update(agent, batch)[0])
