"""Policy distributions on the unit box [0, 1]^d, in the style of brax `training/distribution.py`.

One file on purpose: both policy distributions and the Beta sampler's numerics (gamma
sampler, implicit gradients, special functions) are tested together.

Two distributions share one interface (`sample`, `sample_and_log_prob`, `log_prob`, `entropy`,
`mode`, `mean`); `log_prob` and `entropy` sum over the last (action) axis:

* `Beta`: the paper's policy (Pavlichenko & Behnke 2022, Sec. "Model"), one Beta(alpha_i, beta_i) per
  action dimension. Actions u live in [0, 1]; the map to [-a_max, a_max] belongs to the MDP module,
  not here, so there is no `postprocess` and no Jacobian term.
* `TanhGaussianUnit`: a tanh-squashed Gaussian mapped to [0, 1] (u = (tanh z + 1) / 2), for the
  ablation and the benchmark; its log-prob includes the Jacobian of z -> u.

Fast Beta sampling with an implicit-reparameterisation gradient
---------------------------------------------------------------
`jax.random.beta` differentiated through costs ~20x a Gaussian SAC update on CPU
(docs/platform_notes.md): its gamma gradient iterates a series / continued fraction
until every element converges. Here a Beta sample is x = G1 / (G1 + G2), Gi ~ Gamma(shape_i), with

* forward: Marsaglia & Tsang (2000), exact rejection from a normal proposal, with a FIXED cost and
  no loop. Shapes a < 1 are boosted, G(a) = G(a + 1) * U^(1/a), so the rejection step always sees
  a shape a' >= 1, where one proposal is accepted with probability >= 0.9517 (numerical
  integration at a' = 1; 0.982 at 2, 0.994 at 5). Stage 1 gives every element `num_proposals` = 2
  proposals; stage 2 gathers (top_k) the still-rejected elements (at most 0.24% expected; a static
  budget of 16 + n/64 slots) and gives them 4 fresh proposals. An element whose 6 proposals all fail
  (probability <= 0.049^6 = 1.4e-8) keeps the fallback exp(log(a' - 1/3)), a bias of that size
  in total variation. The boost's uniform is recycled from the accepted proposal (given
  acceptance of (x, u) with probability A(x), u / A(x) is uniform and independent of x), normals
  come from Box-Muller (exp/log/sin are cheap on XLA:CPU, erfinv is not), random words from jax's
  own Threefry-2x32 hash written out as unrolled uint32 ops (`random_words`). Everything is kept
  in log space (log G), so shapes down to 1e-4 neither underflow nor give 0/0, and
  x = sigmoid(log G1 - log G2).
* gradient: implicit reparameterisation (Figurnov et al. 2018) of the boosted variate
  z ~ Gamma(a') with a' = a + [a < 1] >= 1, dz/da' = -(dP(a', z)/da') / p(z; a'), combined with the
  exact pathwise derivative of the boost factor (d/da of log(U)/a = -log(U)/a^2). (z, U) is a valid
  reparameterisation of G(a), so the expected gradient is exact up to the approximation of
  dz/da', which is needed only for a' >= 1:
    - z < 1: the convergent series of the lower incomplete gamma function and its a-derivative,
      d log z / da = -e^z [(log z - psi(a)) S1 - S2], S_k = sum_n (-z)^n / (n! (a + n)^k)
      (8 terms, relative truncation error < 3e-7);
    - z >= 1: the derivative of the Wilson-Hilferty cube-root map at a fixed normal score,
      dz/da ~= s^2 (3/2 - s/2 + 1/(6a)), s = (z/a)^(1/3), times a fitted correction
      1 + v^2 sum_ij C_ij T_i(eps/6.5) T_j(2v - 1) (Chebyshev T, v = a^(-1/2), eps the
      Wilson-Hilferty normal score clipped to [-6.5, 6.5]). The correction vanishes as a -> inf
      where Wilson-Hilferty becomes exact. The 45 coefficients are our own least-squares fit
      (`python -m srcp_jax.agents.distributions` refits them) to central finite differences of
      `scipy.special.gammaincinv` on a' in [1, 4e4], normal scores in [-6.5, 6.5]; maximum
      relative error 4.1e-4 on that domain (also on a random hold-out grid).
  The Beta gradient is then dx/dalpha = x (1 - x) d log G1/dalpha, dx/dbeta = -x (1 - x) d log G2/dbeta.
  Cost: ~100 flops per element, no loops; the gradient is attached with `jax.custom_jvp`, so it is
  evaluated only when the shape parameters are actually differentiated. lgamma, digamma and
  trigamma are replaced by cheap shifted asymptotic series (`lgamma_pos` etc.; XLA's versions cost
  ~8 ns per element on CPU, a log ~0.5 ns).
* XLA:CPU notes that shaped the code (each measured on the SAC update): jax's threefry primitive
  lowers to a rolled while loop (~100 us per call on small arrays); cbrt, sqrt, rsqrt, tanh or a
  concatenate inside a large elementwise fusion stop it from being vectorised (5-10x slower), so
  powers go through exp/log, random words and proposals are kept as separate arrays, and the
  actor's two output halves are separate Dense heads (`networks.Actor`); stage-2 compaction uses
  top_k (cumsum/nonzero are ~5x slower); `optimization_barrier` is dropped by XLA:CPU before fusion.

Conventions
-----------
* Samples are clipped to [SAMPLE_EPS, 1 - SAMPLE_EPS] with SAMPLE_EPS = 1e-6 (representable next to
  1 in float32) by a straight-through clip (value clipped, gradient of the unclipped sample), and
  `log_prob` clips its argument the same way, so log-probs stay finite in float32 for samples at 0
  or 1 and alpha, beta down to 1e-4.
* Mode of Beta(alpha, beta): (alpha - 1)/(alpha + beta - 2) if alpha > 1 and beta > 1; otherwise at
  a bound: alpha <= 1 < beta -> 0; beta <= 1 < alpha -> 1; both <= 1 -> the bound whose density
  grows faster (p(x)/p(1 - x) ~ x^(alpha - beta) as x -> 0): alpha < beta -> 0, alpha > beta -> 1,
  alpha == beta -> 0.5 (Beta(1, 1) is uniform; Beta(a, a), a < 1, is symmetric with two equal
  infinite modes, and 0.5 is the symmetric choice).
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

SAMPLE_EPS = 1e-6
DEFAULT_NUM_PROPOSALS = 2

_SERIES_Z = 1.0  # below: series; at or above: Wilson-Hilferty x fitted correction
_SERIES_TERMS = 8  # truncation < 3e-7 relative for z < 1, shape >= 1
_WH_EPS_CLIP = 6.5
_WH_DEG_EPS, _WH_DEG_V = 8, 4
# C[i, j] multiplies T_i(eps / 6.5) * T_j(2 v - 1) * v^2; refit with `_refit_wh_correction`.
_WH_CORRECTION = np.array(
    [
        [15.3117604, 26.1429975, 15.94612, 6.23896336, 1.2776763],
        [-28.0723492, -48.3258796, -29.6472154, -11.5602017, -2.35850457],
        [23.1786571, 39.4744082, 23.91892, 9.28512084, 1.88515226],
        [-15.9556625, -27.2428989, -16.4717973, -6.32927987, -1.26963715],
        [9.61187343, 16.2426804, 9.66721757, 3.66553867, 0.73058663],
        [-4.66521649, -7.84514436, -4.61667061, -1.725568, -0.338542376],
        [1.82575049, 3.05254454, 1.77806687, 0.65374152, 0.129464709],
        [-0.499808638, -0.833225351, -0.480001496, -0.174075995, -0.0338172516],
        [0.0865676287, 0.144043165, 0.0845479868, 0.0312714651, 0.00679531714],
    ]
)


# --------------------------------------------------------------------------------------------
# Cheap special functions for positive arguments
# --------------------------------------------------------------------------------------------
# XLA's CPU lgamma / digamma cost ~8 ns per element (reflection branch, Lanczos sums) against
# ~0.5 ns for log and ~0.3 ns for a division, and the Beta log-prob and its gradient need six of
# them per action dimension. For x > 0 we shift by 6 (fixed cost, no loop) and use the asymptotic
# series at x + 6 >= 6, whose first omitted terms are below 3e-9. Accuracy against scipy (tested):
# lgamma within 4e-6 relative + 5e-6 absolute, digamma within 4e-5 relative (near its root) + 1e-5
# absolute, trigamma within 1e-5 relative, over [1e-4, 1e3] in float32.

_SHIFT = 6
_HALF_LOG_2PI = float(0.5 * np.log(2.0 * np.pi))


@jax.custom_jvp
def lgamma_pos(x):
    """log Gamma(x) for x > 0."""
    y = x + _SHIFT
    inv = 1.0 / y
    inv2 = inv * inv
    series = inv * (1.0 / 12.0 - inv2 * (1.0 / 360.0 - inv2 * (1.0 / 1260.0)))
    stirling = (y - 0.5) * jnp.log(y) - y + _HALF_LOG_2PI + series
    shift = jnp.log(x * (x + 1.0) * (x + 2.0)) + jnp.log((x + 3.0) * (x + 4.0) * (x + 5.0))
    return stirling - shift


@jax.custom_jvp
def digamma_pos(x):
    """psi(x) = d log Gamma(x) / dx for x > 0."""
    y = x + _SHIFT
    inv = 1.0 / y
    inv2 = inv * inv
    series = jnp.log(y) - 0.5 * inv - inv2 * (1.0 / 12.0 - inv2 * (1.0 / 120.0 - inv2 * (1.0 / 252.0)))
    # sum_k 1/(x + k), k < 6, as p'/p over two triples (2 divisions instead of 6)
    x1, x2, x4, x5 = x + 1.0, x + 2.0, x + 4.0, x + 5.0
    x3 = x + 3.0
    p1, p2 = x * x1 * x2, x3 * x4 * x5
    d1 = x1 * x2 + x * x2 + x * x1
    d2 = x4 * x5 + x3 * x5 + x3 * x4
    return series - (d1 / p1 + d2 / p2)


def trigamma_pos(x):
    """psi'(x) for x > 0 (derivative of `digamma_pos`)."""
    y = x + _SHIFT
    inv = 1.0 / y
    inv2 = inv * inv
    series = inv + inv2 * (0.5 + inv * (1.0 / 6.0 - inv2 * (1.0 / 30.0 - inv2 * (1.0 / 42.0))))
    shift = sum(1.0 / jnp.square(x + k) for k in range(_SHIFT))
    return series + shift


lgamma_pos.defjvps(lambda g, ans, x: g * digamma_pos(x))
digamma_pos.defjvps(lambda g, ans, x: g * trigamma_pos(x))


def betaln_pos(a, b):
    return lgamma_pos(a) + lgamma_pos(b) - lgamma_pos(a + b)


# --------------------------------------------------------------------------------------------
# Gamma: fixed-cost sampler and implicit gradient
# --------------------------------------------------------------------------------------------


def _chebyshev(x, degree):
    ts = [jnp.ones_like(x), x]
    for _ in range(degree - 1):
        ts.append(2.0 * x * ts[-1] - ts[-2])
    return ts[: degree + 1]


def gamma_dlogz_dshape(shape, log_z):
    """d log z / d shape at a fixed quantile, z ~ Gamma(shape, 1), for shape >= 1.

    Elementwise; `log_z` is the log of the sample. Relative error < 5e-4 for shape >= 1 (see the
    module docstring); not meant for shape < 1 with z >= 1 (the sampler never asks for it).
    """
    a = shape
    dtype = a.dtype
    # Series branch, evaluated at min(z, 1) so that the unused branch stays finite. Divisions are
    # the expensive part on CPU: one reciprocal per term, term ratios are constants.
    log_zs = jnp.minimum(log_z, np.log(_SERIES_Z))
    zs = jnp.exp(log_zs)
    term = jnp.ones_like(a)
    r = 1.0 / a
    s1 = r
    s2 = r * r
    for n in range(1, _SERIES_TERMS + 1):
        term = term * zs * (-1.0 / n)
        r = 1.0 / (a + n)
        tr = term * r
        s1 = s1 + tr
        s2 = s2 + tr * r
    series = -jnp.exp(zs) * ((log_zs - digamma_pos(a)) * s1 - s2)
    # Wilson-Hilferty branch, evaluated at max(z, 1).
    # Powers through exp/log: cbrt, sqrt and rsqrt stop XLA:CPU from vectorising the whole fusion.
    log_zf = jnp.maximum(log_z, np.log(_SERIES_Z))
    log_a = jnp.log(a)
    inv_a = 1.0 / a
    s = jnp.exp((log_zf - log_a) * (1.0 / 3.0))  # (z/a)^(1/3)
    g_wh = s * s * (1.5 - 0.5 * s + inv_a * (1.0 / 6.0))
    v = jnp.exp(-0.5 * log_a)  # a^(-1/2)
    eps = 3.0 * (a * v) * (s - 1.0 + inv_a * (1.0 / 9.0))
    t_eps = _chebyshev(jnp.clip(eps, -_WH_EPS_CLIP, _WH_EPS_CLIP) * (1.0 / _WH_EPS_CLIP), _WH_DEG_EPS)
    t_v = _chebyshev(2.0 * v - 1.0, _WH_DEG_V)
    coef = _WH_CORRECTION.astype(dtype)
    corr = jnp.zeros_like(a)
    for i in range(_WH_DEG_EPS + 1):
        row = coef[i, 0] * t_v[0]
        for j in range(1, _WH_DEG_V + 1):
            row = row + coef[i, j] * t_v[j]
        corr = corr + row * t_eps[i]
    fit = g_wh * (1.0 + v * v * corr) * jnp.exp(-log_zf)
    return jnp.where(log_z < np.log(_SERIES_Z), series, fit)


@jax.custom_jvp
def _implicit_log_gamma(shape, log_z):
    """Identity on the value of `log_z`; its tangent w.r.t. `shape` is the implicit gradient."""
    del shape
    return log_z


@_implicit_log_gamma.defjvp
def _implicit_log_gamma_jvp(primals, tangents):
    shape, log_z = primals
    shape_dot, _ = tangents  # the sample itself carries no gradient
    return log_z, gamma_dlogz_dshape(shape, log_z) * shape_dot


_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32_unrolled(k1, k2, x0, x1):
    """Threefry-2x32 with 20 rounds, bit-identical to `jax.extend.random.threefry_2x32` but written
    as plain unrolled uint32 ops: XLA:CPU lowers jax's primitive to a rolled while loop, which
    costs ~100 us per call on small arrays and cannot fuse with its consumers."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))

    def rounds(x0, x1, rotations):
        for r in rotations:
            x0 = x0 + x1
            x1 = (x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))
            x1 = x0 ^ x1
        return x0, x1

    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        x0, x1 = rounds(x0, x1, _THREEFRY_ROTATIONS[i % 2])
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def _raw_threefry_key(key):
    """(k1, k2) uint32 scalars of a threefry key (raw uint32[2] or typed), else None."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.dtype != jax.random.key(0).dtype:
            return None
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        return None
    return key[0], key[1]


def random_words(key, num, shape):
    """`num` independent uint32 arrays of `shape` (a Python list, never stacked).

    Word pair p holds threefry(key, (c, p)) for the flat element counter c, i.e. the Threefry-2x32
    hash jax itself uses, applied to distinct counters. Returning separate arrays matters on
    XLA:CPU: a concatenate or stack in a fusion stops it from vectorising, which cost more than
    the hashing itself. Keys other than threefry fall back to `jax.random.bits`.
    """
    k = _raw_threefry_key(key)
    if k is None:
        bits = jax.random.bits(key, (num,) + tuple(shape))
        return [bits[i] for i in range(num)]
    c = jnp.arange(int(np.prod(shape)), dtype=jnp.uint32).reshape(shape)
    words = []
    for p in range((num + 1) // 2):
        y0, y1 = _threefry2x32_unrolled(k[0], k[1], c, jnp.full(shape, p, jnp.uint32))
        words += [y0, y1]
    return words[:num]


def _uniform_open(bits, dtype):
    """Uniform on (0, 1) with 24-bit resolution: (k + 1/2) / 2^24."""
    return ((bits >> 8).astype(dtype) + 0.5) * np.asarray(2.0**-24, dtype)


def _marsaglia_tsang_block(key, shape_prop, num_proposals):
    """`num_proposals` Marsaglia-Tsang proposals per element (shape_prop >= 1), first accepted kept.

    Returns (accepted, log z, log U): z ~ Gamma(shape_prop) where accepted (else the fallback log d),
    and U ~ Uniform(0, 1) independent of z, recycled from the accepted proposal: given acceptance of
    (x, u) with probability A(x), u / A(x) is uniform and independent of x (log U = log u - log A).
    """
    dtype = shape_prop.dtype
    k = num_proposals
    m = (k + 1) // 2  # Box-Muller pairs
    words = random_words(key, 2 * m + k, shape_prop.shape)
    # Box-Muller (exact; ~10x cheaper than erfinv on XLA:CPU); |x| <= 5.9 with 24-bit uniforms.
    # sqrt/rsqrt are written as exp(0.5 log .): they too stop XLA:CPU from vectorising a fusion.
    xs = []
    for i in range(m):
        radius = jnp.exp(0.5 * jnp.log(-2.0 * jnp.log(_uniform_open(words[i], dtype))))
        angle = np.asarray(2.0 * np.pi, dtype) * _uniform_open(words[m + i], dtype)
        xs += [radius * jnp.cos(angle), radius * jnp.sin(angle)]
    d = shape_prop - 1.0 / 3.0
    log_d = jnp.log(d)
    c = jnp.exp(-0.5 * (np.log(9.0) + log_d))  # 1 / sqrt(9 d)
    props = []
    for i in range(k):
        x = xs[i]
        log_u = jnp.log(_uniform_open(words[2 * m + i], dtype))
        t = 1.0 + c * x
        valid = t > 0.0
        log_v = 3.0 * jnp.log(jnp.where(valid, t, 1.0))
        log_accept = 0.5 * x * x + d - d * (t * t * t) + d * log_v  # log A(x) <= 0
        props.append((valid & (log_u < log_accept), log_d + log_v, log_u - log_accept))
    log_z = log_d  # fallback if every proposal is rejected
    log_boost_u = jnp.zeros_like(d)
    accepted = jnp.zeros(d.shape, bool)
    for ok, log_zi, log_ui in props:  # the first accepted proposal wins
        take = ok & ~accepted
        log_z = jnp.where(take, log_zi, log_z)
        log_boost_u = jnp.where(take, log_ui, log_boost_u)
        accepted = accepted | ok
    return accepted, log_z, jnp.minimum(log_boost_u, 0.0)


def _sample_log_gamma_raw(key, shape, num_proposals, num_retry_proposals=4):
    """(shape', log z', log U): z' ~ Gamma(shape'), shape' = shape + [shape < 1] >= 1, U ~ U(0, 1).

    Stage 1 runs `num_proposals` proposals on every element. Stage 2 gathers (top_k) up to
    `16 + n // 64` elements that were still rejected (static size; at shape' >= 1 a proposal is
    rejected with probability <= 0.049, so stage 1 with 2 proposals leaves <= 0.24% of the
    elements) and gives them `num_retry_proposals` fresh proposals. The result is an exact
    rejection sampler unless all proposals of an element fail or more elements fail than stage 2
    holds; then the element keeps the fallback exp(log(shape' - 1/3)). For 2 + 4 proposals the
    first has probability <= 0.049^6 = 1.4e-8 per element, the second is negligible (a Poisson
    tail far beyond its mean).
    """
    shape_prop = jnp.where(shape < 1.0, shape + 1.0, shape)
    flat = shape_prop.reshape(-1)
    n = flat.shape[0]
    key1, key2 = jax.random.split(key)
    accepted, log_z, log_u = _marsaglia_tsang_block(key1, flat, num_proposals)
    if num_retry_proposals > 0:
        # Compaction by top_k (cumsum- and nonzero-based compaction are ~5x slower on XLA:CPU):
        # the first `size` rejected elements get a retry slot; results go back by a small scatter.
        size = min(n, 16 + n // 64)
        score = jnp.where(accepted, 0.0, (n - jnp.arange(n)).astype(jnp.float32))
        top, idx = jax.lax.top_k(score, size)
        acc2, log_z2, log_u2 = _marsaglia_tsang_block(key2, flat[idx], num_retry_proposals)
        target = jnp.where((top > 0) & acc2, idx, n)  # index n is dropped
        log_z = log_z.at[target].set(log_z2, mode="drop")
        log_u = log_u.at[target].set(log_u2, mode="drop")
    return shape_prop, log_z.reshape(shape.shape), log_u.reshape(shape.shape)


def sample_log_gamma(key, shape, num_proposals=DEFAULT_NUM_PROPOSALS):
    """log G for G ~ Gamma(shape, 1), any shape > 0; differentiable in `shape` (implicit gradient).

    Shapes below 1 use G(a) = G(a + 1) * U^(1/a), kept in log space (no underflow down to 1e-4).
    """
    shape_prop, log_zp, log_u = jax.lax.stop_gradient(
        _sample_log_gamma_raw(key, jax.lax.stop_gradient(shape), num_proposals)
    )
    shape_prop = jnp.where(shape < 1.0, shape + 1.0, shape)  # differentiable copy
    log_zp = _implicit_log_gamma(shape_prop, log_zp)
    return log_zp + jnp.where(shape < 1.0, log_u / shape, 0.0)


def sample_beta_logit(key, alpha, beta, num_proposals=DEFAULT_NUM_PROPOSALS):
    """logit(x) = log G1 - log G2 of a Beta(alpha, beta) draw (same shape as alpha, beta)."""
    alpha, beta = jnp.broadcast_arrays(alpha, beta)
    key_a, key_b = jax.random.split(key)  # two calls rather than a stack (see `random_words`)
    return sample_log_gamma(key_a, alpha, num_proposals) - sample_log_gamma(key_b, beta, num_proposals)


def sample_beta(key, alpha, beta, num_proposals=DEFAULT_NUM_PROPOSALS):
    """Beta(alpha, beta) draw in [0, 1] (unclipped) with implicit-reparameterisation gradients."""
    return jax.nn.sigmoid(sample_beta_logit(key, alpha, beta, num_proposals))


@jax.custom_jvp
def _clip_straight_through(x, lo, hi):
    """clip(x, lo, hi) exactly in value, with the gradient of the unclipped x."""
    return jnp.clip(x, lo, hi)


_clip_straight_through.defjvps(lambda g, ans, x, lo, hi: g, None, None)


# --------------------------------------------------------------------------------------------
# Elementwise Beta formulas
# --------------------------------------------------------------------------------------------


def beta_log_prob(x, alpha, beta, eps=SAMPLE_EPS):
    """Elementwise log density, x clipped to [eps, 1 - eps]."""
    x = jnp.clip(x, eps, 1.0 - eps)
    return (alpha - 1.0) * jnp.log(x) + (beta - 1.0) * jnp.log1p(-x) - betaln_pos(alpha, beta)


def beta_entropy(alpha, beta):
    """Elementwise differential entropy (nats)."""
    return (
        betaln_pos(alpha, beta)
        - (alpha - 1.0) * digamma_pos(alpha)
        - (beta - 1.0) * digamma_pos(beta)
        + (alpha + beta - 2.0) * digamma_pos(alpha + beta)
    )


def beta_mode(alpha, beta):
    """Elementwise mode, with the boundary conventions of the module docstring."""
    alpha, beta = jnp.broadcast_arrays(alpha, beta)
    interior = (alpha - 1.0) / jnp.maximum(alpha + beta - 2.0, 1e-12)
    a_small, b_small = alpha <= 1.0, beta <= 1.0
    both = jnp.where(alpha < beta, 0.0, jnp.where(alpha > beta, 1.0, 0.5))
    return jnp.where(
        a_small & b_small,
        both,
        jnp.where(a_small, 0.0, jnp.where(b_small, 1.0, interior)),
    ).astype(alpha.dtype)


# --------------------------------------------------------------------------------------------
# Distribution objects
# --------------------------------------------------------------------------------------------


@struct.dataclass
class Beta:
    """Independent Beta(alpha_i, beta_i) over the last axis; events live in [0, 1]^d.

    sampler: "implicit" (fixed-cost Marsaglia-Tsang + implicit gradient, the default) or "jax"
    (`jax.random.beta`, differentiated through; ~20x slower update, kept for the benchmark).
    """

    alpha: jax.Array
    beta: jax.Array
    eps: float = struct.field(pytree_node=False, default=SAMPLE_EPS)
    sampler: str = struct.field(pytree_node=False, default="implicit")
    num_proposals: int = struct.field(pytree_node=False, default=DEFAULT_NUM_PROPOSALS)

    def sample(self, key):
        if self.sampler == "implicit":
            x = sample_beta(key, self.alpha, self.beta, self.num_proposals)
        elif self.sampler == "jax":
            a, b = jnp.broadcast_arrays(self.alpha, self.beta)
            x = jax.random.beta(key, a, b, dtype=a.dtype)
        else:
            raise ValueError(f"unknown Beta sampler {self.sampler!r}")
        return _clip_straight_through(x, self.eps, 1.0 - self.eps)

    def log_prob(self, x):
        return jnp.sum(beta_log_prob(x, self.alpha, self.beta, self.eps), axis=-1)

    def sample_and_log_prob(self, key):
        x = self.sample(key)
        return x, self.log_prob(x)

    def entropy(self, key=None):
        del key  # closed form
        return jnp.sum(beta_entropy(self.alpha, self.beta), axis=-1)

    def mode(self):
        return beta_mode(self.alpha, self.beta)

    def mean(self):
        return self.alpha / (self.alpha + self.beta)


_LOG2 = float(np.log(2.0))


def _log_abs_det_unit_tanh(z):
    """log |du/dz| for u = (tanh z + 1)/2, stable: log 2 - 2z - 2 softplus(-2z)."""
    return _LOG2 - 2.0 * z - 2.0 * jax.nn.softplus(-2.0 * z)


@struct.dataclass
class TanhGaussianUnit:
    """u = (tanh(z) + 1) / 2 with z ~ N(loc, scale^2), independent over the last axis."""

    loc: jax.Array
    scale: jax.Array
    eps: float = struct.field(pytree_node=False, default=SAMPLE_EPS)

    def _base_log_prob(self, z):
        return (
            -0.5 * jnp.square((z - self.loc) / self.scale)
            - jnp.log(self.scale)
            - 0.5 * np.log(2.0 * np.pi)
        )

    def sample_and_log_prob(self, key):
        z = self.loc + self.scale * jax.random.normal(key, self.loc.shape, self.loc.dtype)
        u = _clip_straight_through(0.5 * (jnp.tanh(z) + 1.0), self.eps, 1.0 - self.eps)
        log_prob = jnp.sum(self._base_log_prob(z) - _log_abs_det_unit_tanh(z), axis=-1)
        return u, log_prob

    def sample(self, key):
        return self.sample_and_log_prob(key)[0]

    def log_prob(self, u):
        u = jnp.clip(u, self.eps, 1.0 - self.eps)
        z = jnp.arctanh(2.0 * u - 1.0)
        return jnp.sum(self._base_log_prob(z) - _log_abs_det_unit_tanh(z), axis=-1)

    def entropy(self, key):
        """One-sample estimate: Gaussian entropy + E[log |du/dz|] (as brax does)."""
        z = self.loc + self.scale * jax.random.normal(key, self.loc.shape, self.loc.dtype)
        base = 0.5 + 0.5 * np.log(2.0 * np.pi) + jnp.log(self.scale)
        return jnp.sum(base + _log_abs_det_unit_tanh(z), axis=-1)

    def mode(self):
        return 0.5 * (jnp.tanh(self.loc) + 1.0)

    def mean(self):
        raise NotImplementedError("no closed form; use the mode or a Monte-Carlo average")


# --------------------------------------------------------------------------------------------
# Maps from actor outputs to distributions
# --------------------------------------------------------------------------------------------


def beta_from_actor_output(
    raw,
    *,
    param_min=1e-5,
    param_scale=10.0,
    eps=SAMPLE_EPS,
    sampler="implicit",
    num_proposals=DEFAULT_NUM_PROPOSALS,
):
    """Paper head: (alpha, beta) = param_scale * clip(sigmoid(raw), param_min, 1).

    `raw` is the actor's 2d outputs, either one array (..., 2d) or the pair (first, second) that
    `networks.Actor` returns: raw[..., :d] (first) parameterise alpha and raw[..., d:] (second)
    parameterise beta (d = action size), so alpha_i, beta_i lie in [1e-4, 10] with the defaults.
    """
    first, second = _halves(raw)
    head = lambda r: param_scale * jnp.clip(jax.nn.sigmoid(r), param_min, 1.0)
    return Beta(head(first), head(second), eps=eps, sampler=sampler, num_proposals=num_proposals)


def _halves(raw):
    if isinstance(raw, (tuple, list)):
        return raw
    return jnp.split(raw, 2, axis=-1)


def tanh_gaussian_from_actor_output(raw, *, min_std=1e-3, eps=SAMPLE_EPS):
    """raw[..., :d] (first) is the pre-tanh mean, raw[..., d:] (second) the scale via
    softplus(.) + min_std; `raw` is one array or the (first, second) pair."""
    loc, scale_raw = _halves(raw)
    return TanhGaussianUnit(loc, jax.nn.softplus(scale_raw) + min_std, eps=eps)


# --------------------------------------------------------------------------------------------
# Refitting the Wilson-Hilferty correction (development only; needs scipy)
# --------------------------------------------------------------------------------------------


def _refit_wh_correction(num_lawson_iters=60):
    """Least-squares (Lawson-reweighted towards minimax) refit of `_WH_CORRECTION`.

    Reference: central finite differences (relative step 1e-5) of scipy's inverse regularised
    incomplete gamma function at a fixed normal score, on shape' = 1/v^2, v in [0.005, 1] (160
    points), normal scores in [-6.5, 6.5] (261 points), keeping z >= 1. Returns (C, max rel err).
    """
    from scipy import special, stats

    def quantile(a, n):
        lo = special.gammaincinv(a, stats.norm.cdf(n))
        hi = special.gammainccinv(a, stats.norm.sf(n))
        return np.where(n > 0, hi, lo)

    def cheb(x, deg):
        t = [np.ones_like(x), x]
        for _ in range(deg - 1):
            t.append(2 * x * t[-1] - t[-2])
        return t[: deg + 1]

    v, n = [g.ravel() for g in np.meshgrid(np.linspace(0.005, 1, 160), np.linspace(-6.5, 6.5, 261), indexing="ij")]
    a = 1 / v**2
    z = quantile(a, n)
    keep = np.isfinite(z) & (z >= _SERIES_Z)
    a, v, n, z = a[keep], v[keep], n[keep], z[keep]
    h = 1e-5 * a
    ref = (quantile(a + h, n) - quantile(a - h, n)) / (2 * h)
    s = np.cbrt(z / a)
    ratio = ref / (s * s * (1.5 - 0.5 * s + 1 / (6 * a)))
    eps = 3 * np.sqrt(a) * (s - 1 + 1 / (9 * a))
    te = cheb(np.clip(eps, -_WH_EPS_CLIP, _WH_EPS_CLIP) / _WH_EPS_CLIP, _WH_DEG_EPS)
    tv = cheb(2 * v - 1, _WH_DEG_V)
    feats = np.stack([v * v * ti * tj for ti in te for tj in tv], -1)
    w = np.ones_like(ratio)
    best = None
    for _ in range(num_lawson_iters):
        c, *_ = np.linalg.lstsq(feats * w[:, None], (ratio - 1) * w, rcond=None)
        err = (1 + feats @ c) / ratio - 1
        if best is None or np.abs(err).max() < best[1]:
            best = (c, np.abs(err).max())
        w = w * np.sqrt(np.abs(err) + 1e-12)
        w /= w.mean()
    return best[0].reshape(_WH_DEG_EPS + 1, _WH_DEG_V + 1), best[1]


if __name__ == "__main__":
    coef, max_err = _refit_wh_correction()
    print(f"max relative error {max_err:.2e}")
    for row in coef:
        print("    [" + ", ".join(f"{x:.9g}" for x in row) + "],")
