"""The probabilistic certificate and the falsification (jaxacro.evidence, docs/cycle.md §5–§6)."""

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.stats

from jaxacro import designs as D
from jaxacro.errors import InputError
from jaxacro.walking import evidence as ev
from jaxacro.walking import gait as G
from jaxacro.walking import poincare

U_MAX = 10.0
N_PER_STEP = 128  # the walk study's grid: at 64 the integrator's fixed point is ~1e-5 off x*, which
# fails WALK_TOL (relative to the start's error) for starts below ~1% error
STEPS = 20  # enough steps for a walk to converge to WALK_TOL (about 0.4–0.6 per step)


def test_clopper_pearson_against_the_binomial_tail():
    for k, n, beta in [(0, 100, 1e-6), (1, 2000, 1e-6), (7, 500, 1e-3), (30, 40, 0.05)]:
        p = ev.clopper_pearson_upper(k, n, beta)
        # the defining property: P(Bin(n, p) ≤ k) = β, and larger p is less likely
        assert scipy.stats.binom.cdf(k, n, p) == pytest.approx(beta, rel=1e-6)
        assert scipy.stats.binom.cdf(k, n, p * 1.01) < beta
        assert p == pytest.approx(scipy.stats.beta.ppf(1 - beta, k + 1, n - k), rel=1e-12)
    assert ev.clopper_pearson_upper(5, 5, 0.1) == 1.0


def test_epsilon_without_failures_is_the_spec_bound_and_close_to_clopper_pearson():
    n, beta = 10000, 1e-6
    eps = ev.epsilon(0, n, beta)
    assert eps == pytest.approx(math.log(1e6) / n, rel=1e-15)
    # 1 − β^{1/n} (Clopper–Pearson at k = 0) ≤ ln(1/β)/n, and they agree to O(1/n)
    cp0 = ev.clopper_pearson_upper(0, n, beta)
    assert cp0 == pytest.approx(1 - beta ** (1 / n), rel=1e-9)
    assert cp0 <= eps <= cp0 * (1 + 1e-2)
    assert ev.epsilon(3, n, beta) == ev.clopper_pearson_upper(3, n, beta)
    with pytest.raises(InputError):
        ev.epsilon(0, n, 1.5)


def test_uniform_samples_in_an_ellipsoid_have_the_closed_form_moments():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((4, 4))
    P = A @ A.T + 0.5 * np.eye(4)
    e = ev.sample_ellipsoid(P, 200_000, 11)
    assert np.all(np.einsum("bi,ij,bj->b", e, P, e) <= 1 + 1e-12)
    # uniform in the unit ball of R^d: E uuᵀ = I/(d + 2); e = L⁻ᵀu ⇒ E eeᵀ = P⁻¹/(d + 2)
    cov = e.T @ e / e.shape[0]
    ref = np.linalg.inv(P) / 6
    assert np.max(np.abs(cov - ref)) < 0.02 * np.max(np.abs(ref))
    assert np.max(np.abs(e.mean(axis=0))) < 0.01 * np.sqrt(np.max(np.diag(ref)))
    # the radial law: P(V ≤ v) = v^{d/2} = v² for d = 4
    V = np.einsum("bi,ij,bj->b", e, P, e)
    assert scipy.stats.kstest(V, lambda v: np.clip(v, 0, 1) ** 2).pvalue > 1e-3
    b = ev.sample_ellipsoid(P, 1000, 12, boundary=True)
    assert np.allclose(np.einsum("bi,ij,bj->b", b, P, b), 1.0, rtol=1e-12)


def test_probabilistic_shrinks_below_every_failing_start():
    """With a stand-in walker that fails every start beyond a level, the scale ends below it
    and the certificate's records are consistent."""
    g = _gait()
    P = np.diag([1.0, 2.0, 3.0, 4.0])

    def walk(g_, K, x0s, u_max, n_steps):
        e = np.asarray(x0s) - np.asarray(g_.x0)
        return np.sqrt(np.einsum("bi,ij,bj->b", e, P, e)) < 0.3

    c = ev.probabilistic_certificate(
        g, np.zeros(4), P, U_MAX, n=400, n_boundary=100, n_steps=5, seed=1, walk=walk
    )
    assert c.failures == 0 and c.boundary_failures == 0
    assert 0 < c.scale < 0.3 and c.rounds[0][0] == 1.0 and c.rounds[0][1] > 0
    assert c.epsilon == pytest.approx(math.log(1e6) / 400)
    Jx = ev.delta_map(g)
    r = c.radius_delta
    for corner in ([1, 1], [1, -1]):
        e = Jx @ (r * np.array(corner))
        assert e @ P @ e == pytest.approx(c.scale**2, rel=1e-9)
    assert set(c.to_json()) == {
        "P",
        "scale",
        "radius_delta",
        "n",
        "n_boundary",
        "n_steps",
        "failures",
        "epsilon",
        "beta",
    }


_CACHE = {}


def _gait():
    if "g" not in _CACHE:
        _CACHE["g"] = G.solve_gait(n_steps=256)
    return _CACHE["g"]


@pytest.fixture(scope="module")
def setup():
    g = _gait()
    _, mu = G.mu_samples(g, 100)
    K = np.asarray(D.build("h2-box", mu).K)
    # a discrete Lyapunov metric of the return map in state errors (MᵀPM = λ²(P − I) ≺ λ²P,
    # λ = 0.9), scaled to δ-box radius 1: first order, V(e_k) ≤ λ^{2k}V(e_0) for small e
    M = poincare.jacobian_autodiff(g, K)
    P = scipy.linalg.solve_discrete_lyapunov((M / 0.9).T, np.eye(4))
    P = P * ev.radius_delta(g, P) ** 2
    return g, K, P


def test_walk_success_matches_the_walk_study_definition(setup):
    g, K, P = setup
    x0 = np.asarray(g.x0)
    starts = np.stack([x0 + np.r_[0, 0, 0.01 * x0[2], 0.01 * x0[3]], x0 + np.r_[0, 0, 5, -5]])
    ok = ev.walk_success(g, K, starts, U_MAX, STEPS, n_per_step=N_PER_STEP, chunk=8)
    assert ok.tolist() == [True, False]


def test_falsification_finds_a_failure_in_a_huge_region_and_none_in_a_tiny_one(setup):
    g, K, P = setup
    kw = dict(
        n_starts=8,
        iterations=3,
        k_steps=2,
        n_random=8,
        n_validate=8,
        n_steps=STEPS,
        n_per_step=N_PER_STEP,
        seed=0,
    )
    big = ev.falsify(g, K, P, U_MAX, scale=3.0, **kw)  # |δ| up to 300%
    assert big.found_failure and big.failures >= 1
    e = big.worst_start - np.asarray(g.x0)
    assert e @ P @ e <= 9.0 * (1 + 1e-9)
    assert not ev.walk_success(g, K, big.worst_start[None], U_MAX, STEPS, N_PER_STEP, 8)[0]
    tiny = ev.falsify(g, K, P, U_MAX, scale=0.01, **kw)  # |δ| ≤ 1%
    assert not tiny.found_failure and tiny.n_validated == 8
    assert tiny.worst_margin < 0  # the contraction claim holds there
    assert set(tiny.to_json()) == {
        "n_starts",
        "iterations",
        "against",
        "found_failure",
        "worst_start",
        "worst_margin",
    }


def test_forward_gradient_of_the_measure_against_finite_differences(setup):
    g, K, P = setup
    z = np.array([[0.3, -0.2, 0.5, 0.1]])
    m, gz = ev.measure_and_grad(g, K, P, U_MAX, z, 0.9, 2, N_PER_STEP, scale=0.05)
    h = 1e-5
    for i in range(4):
        dz = np.zeros((1, 4))
        dz[0, i] = h
        mp = ev.measure_and_grad(g, K, P, U_MAX, z + dz, 0.9, 2, N_PER_STEP, scale=0.05)[0]
        mm = ev.measure_and_grad(g, K, P, U_MAX, z - dz, 0.9, 2, N_PER_STEP, scale=0.05)[0]
        assert gz[0, i] == pytest.approx((mp[0] - mm[0]) / (2 * h), rel=1e-4, abs=1e-6)
    assert np.isfinite(m[0])
