"""The linearising transform (docs/method.md §2): inverse, α/β, the ξ-chain, branch continuity,
bounds."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxacro import coords
from jaxacro.model import DEFAULT_PARAMS, dynamics, mass_matrix

P = DEFAULT_PARAMS


def _regular_states(n, seed=0, s_min=0.5):
    """Random states in the Lemma 2.1 region with |s(q)| ≥ s_min (well inside the regular set)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q1 = rng.uniform(-1.2, 1.2)
        q12 = rng.uniform(np.pi / 2 + 0.2, 3 * np.pi / 2 - 0.2)
        q = np.array([q1, q12 - q1])
        if abs(float(coords.singularity(P, q))) >= s_min:
            out.append(np.concatenate([q, rng.uniform(-8, 8, 2)]))
    return np.array(out)


def test_inverse_is_identity_on_regular_states():
    xs = _regular_states(200)
    fwd = jax.jit(jax.vmap(lambda x: coords.to_xi(P, x)))
    # warm start the Newton solve in the right q2 sheet, as a controller would
    inv = jax.jit(jax.vmap(lambda xi, g: coords.from_xi(P, xi, q2_guess=g)))
    guesses = xs[:, 1] + 0.3 * np.sign(np.random.default_rng(3).standard_normal(200))
    back = inv(fwd(xs), guesses)
    np.testing.assert_allclose(back, xs, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fwd(back), fwd(xs), rtol=0, atol=1e-9)


def test_inverse_from_default_guess_on_the_walking_range():
    # near the step (q2 ∈ π ± 2a) the default guess q2 = π converges
    rng = np.random.default_rng(5)
    q = np.stack([rng.uniform(-0.6, 0.6, 100), np.pi + rng.uniform(-1.1, 1.1, 100)], axis=1)
    xs = np.concatenate([q, rng.uniform(-8, 8, (100, 2))], axis=1)
    xs = xs[np.abs(np.asarray(jax.vmap(lambda q: coords.singularity(P, q))(xs[:, :2]))) > 0.5]
    back = jax.vmap(lambda x: coords.from_xi(P, coords.to_xi(P, x)))(xs)
    np.testing.assert_allclose(back, xs, rtol=0, atol=1e-10)


def test_alpha_beta_closed_form_vs_jvp_vs_finite_differences():
    xs = _regular_states(30, seed=1)
    xi4 = lambda x: coords.to_xi(P, x)[3]  # noqa: E731
    for x in xs:
        a, b = coords.alpha_beta(P, x)
        # jvp of ξ4 along the vector field: dξ4/dt = α τ + β is affine in τ
        d0 = jax.jvp(xi4, (x,), (dynamics(P, x, 0.0),))[1]
        d1 = jax.jvp(xi4, (x,), (dynamics(P, x, 1.0),))[1]
        np.testing.assert_allclose(b, d0, rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(a, d1 - d0, rtol=1e-11, atol=1e-9)
        # central finite differences of ξ4 along the flow direction, τ = 2
        v = np.asarray(dynamics(P, x, 2.0))
        eps = 1e-6
        fd = (float(xi4(x + eps * v)) - float(xi4(x - eps * v))) / (2 * eps)
        np.testing.assert_allclose(fd, a * 2.0 + b, rtol=1e-6, atol=1e-5)


def test_alpha_is_det_phi2_over_det_d():
    for x in _regular_states(20, seed=2):
        m = np.asarray(coords.phi2(P, x[:2]))
        d = np.asarray(mass_matrix(P, x[:2]))
        np.testing.assert_allclose(
            coords.alpha(P, x), np.linalg.det(m) / np.linalg.det(d), rtol=1e-12
        )


def test_xi_dynamics_equal_the_chain():
    """dξ/dt = J_T(x) ẋ equals (ξ2/d11, ξ3, ξ4, α τ + β) on random states and torques."""
    rng = np.random.default_rng(4)
    for x in _regular_states(30, seed=3):
        tau = rng.uniform(-10, 10)
        dxi = jax.jvp(lambda x: coords.to_xi(P, x), (x,), (dynamics(P, x, tau),))[1]
        xi = coords.to_xi(P, x)
        a, b = coords.alpha_beta(P, x)
        chain = np.array([xi[1] / coords.d11(P, x[1]), xi[2], xi[3], a * tau + b])
        np.testing.assert_allclose(dxi, chain, rtol=1e-11, atol=1e-9)
        # the same chain from ξ alone (q2 = φ2(ξ1, ξ3) by the Newton inverse)
        np.testing.assert_allclose(coords.xi_dot(P, xi, a * tau + b), chain, rtol=1e-10)


def test_p_derivative_is_d12_over_d11_and_continuous_through_pi():
    q2 = jnp.linspace(0.05, 2 * np.pi - 0.05, 400)
    dp = jax.vmap(jax.grad(lambda q2: coords.p_of_q(P, jnp.stack([0.0, q2]))))(q2)
    m = jax.vmap(lambda q2: coords.phi2(P, jnp.stack([0.0, q2])))(q2)
    np.testing.assert_allclose(dp, m[:, 0, 1] / m[:, 0, 0], rtol=1e-12)
    # continuity at q2 = π, where tan(q2/2) blows up
    eps = 1e-7
    left = coords.p_of_q(P, jnp.array([0.0, np.pi - eps]))
    right = coords.p_of_q(P, jnp.array([0.0, np.pi + eps]))
    assert abs(float(right - left)) < 1e-6
    # and agreement with the paper's printed arctan(k tan(q2/2)) away from π
    c, k = coords._c_k(P)
    for v in (0.3, 1.5, 2.9):
        paper = 0.0 + v / 2 + c * np.arctan(k * np.tan(v / 2))
        np.testing.assert_allclose(coords.p_of_q(P, jnp.array([0.0, v])), paper, rtol=1e-13)
    # on (π, 2π) the continuous branch is the printed one shifted by c·π
    v = 4.0
    paper = v / 2 + c * (np.arctan(k * np.tan(v / 2)) + np.pi)
    np.testing.assert_allclose(coords.p_of_q(P, jnp.array([0.0, v])), paper, rtol=1e-13)


def test_inverse_d11_bounds():
    a_min, a_max = coords.a_bounds(P)
    inv = 1.0 / np.asarray(coords.d11(P, jnp.linspace(0, 2 * np.pi, 1001)))
    assert a_min <= inv.min() + 1e-15 and inv.max() <= a_max + 1e-15
    np.testing.assert_allclose([inv.min(), inv.max()], [a_min, a_max], rtol=1e-12)


def test_lemma_region_and_singularity():
    assert bool(coords.in_lemma_region(jnp.array([0.0, np.pi])))
    assert not bool(coords.in_lemma_region(jnp.array([0.0, 0.2])))  # swing leg up
    assert not bool(coords.in_lemma_region(jnp.array([1.7, np.pi])))  # stance leg below ground
    # s(q) = det Φ1 (the Jacobian of (ξ1, ξ3) with respect to q)
    for x in _regular_states(10, seed=6, s_min=0.0):
        j = jax.jacfwd(
            lambda q: coords.to_xi(P, jnp.concatenate([q, jnp.zeros(2)]))[jnp.array([0, 2])]
        )(x[:2])
        np.testing.assert_allclose(
            coords.singularity(P, x[:2]), np.linalg.det(j), rtol=1e-10, atol=1e-12
        )
        np.testing.assert_allclose(coords.phi1(P, x[:2]), j, rtol=1e-12, atol=1e-12)
