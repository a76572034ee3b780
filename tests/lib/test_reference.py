"""The pseudo-passive reference step (docs/method.md §3) and μ(t) (docs/method.md §4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import coords, errordyn
from jaxacro import reference as R
from jaxacro.model import DEFAULT_PARAMS, Params


@pytest.fixture(scope="module")
def ref(paper_ref):
    return paper_ref  # R.pseudo_passive_step(), built once per session (tests/conftest.py)


def test_xi4_constant_and_xi3_linear(ref):
    xi = np.asarray(ref.xi)
    t = np.asarray(ref.t)
    assert np.max(np.abs(xi[:, 3] - xi[0, 3])) < 1e-9
    np.testing.assert_allclose(xi[:, 2], xi[0, 2] + xi[0, 3] * t, rtol=0, atol=1e-9)
    # ξ2 quadratic: σ(t) = σ0 + ξ3(0) t + ξ4 t²/2
    np.testing.assert_allclose(
        xi[:, 1], ref.sigma0 + xi[0, 2] * t + xi[0, 3] * t**2 / 2, rtol=0, atol=1e-9
    )
    # w = α τ_ref + β = 0 along the step
    w = jax.vmap(
        lambda x, u: sum(v * c for v, c in zip(coords.alpha_beta(ref.params, x), (u, 1.0)))
    )(ref.x, ref.tau)
    assert np.max(np.abs(w)) < 1e-9


def test_step_ends_at_mirror_configuration_with_same_velocity(ref):
    a = ref.a
    np.testing.assert_allclose(ref.x[0, :2], [-a, np.pi + 2 * a], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref.x[-1, :2], [a, np.pi - 2 * a], rtol=0, atol=1e-8)
    np.testing.assert_allclose(ref.x[-1, 2:], ref.x[0, 2:], rtol=0, atol=1e-8)
    # mirror + time-reversal symmetry along the whole step, not only at its ends:
    # q(T − t) = (−q1(t), 2π − q2(t)) and hence dq(T − t) = dq(t)
    x, xr = np.asarray(ref.x), np.asarray(ref.x)[::-1]
    np.testing.assert_allclose(xr[:, 0], -x[:, 0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(xr[:, 1], 2 * np.pi - x[:, 1], rtol=0, atol=1e-8)
    np.testing.assert_allclose(xr[:, 2], x[:, 2], rtol=0, atol=1e-8)
    np.testing.assert_allclose(xr[:, 3], x[:, 3], rtol=0, atol=1e-8)


def test_reference_converged_in_grid_size(ref):
    coarse = R.pseudo_passive_step(n_steps=1024)
    assert abs(coarse.sigma0 - ref.sigma0) < 1e-10
    np.testing.assert_allclose(coarse.x[-1], ref.x[-1], rtol=0, atol=1e-10)


def test_spec_checks_at_defaults(ref):
    """docs/method.md §10 values from an independent computation."""
    assert abs(ref.sigma0 - 2.77200) < 1e-5
    np.testing.assert_allclose(ref.x[0, 2:], [4.2154, -6.8537], rtol=0, atol=1e-4)
    _, mu = R.mu_samples(ref, 279)
    np.testing.assert_allclose(mu.min(0), [-1.99986, 1.29662, -0.19900], rtol=0, atol=1e-5)
    np.testing.assert_allclose(mu.max(0), [1.99986, 1.53516, 0.19900], rtol=0, atol=1e-5)
    assert np.argmax(mu[:, 1]) == 139  # T/2 of 279 samples
    assert np.argmin(mu[:, 0]) in (0, 278) and np.argmax(mu[:, 0]) in (0, 278)
    assert np.max(np.abs(ref.tau)) < 0.63


def test_hermite_interpolation_between_nodes(ref):
    """Interpolated states at midpoints equal a grid twice as fine at its own nodes."""
    fine = R.pseudo_passive_step(n_steps=8192)
    mids = np.asarray(fine.t[1::2])
    interp = jax.vmap(lambda t: R.reference_state(ref, t))(mids)
    np.testing.assert_allclose(interp, fine.x[1::2], rtol=0, atol=1e-10)
    interp_xi = jax.vmap(lambda t: R.reference_xi(ref, t))(mids)
    np.testing.assert_allclose(interp_xi, fine.xi[1::2], rtol=0, atol=1e-9)
    # interpolation reproduces the nodes exactly
    np.testing.assert_allclose(
        jax.vmap(lambda t: R.reference_state(ref, t))(ref.t[::97]), ref.x[::97], rtol=0, atol=1e-12
    )


def test_mu_closed_form_equals_autodiff(ref):
    xs = ref.x[::64]
    closed = jax.vmap(lambda x: errordyn.mu(ref.params, x))(xs)
    auto = jax.vmap(lambda x: errordyn.mu_autodiff(ref.params, x))(xs)
    np.testing.assert_allclose(closed, auto, rtol=1e-9, atol=1e-9)


def test_mu_equals_finite_difference_linearisation(ref):
    """μ linearises dξ1/dt = ξ2/d11(φ2(ξ1, ξ3)): check by central differences in ξ."""
    x = ref.x[1000]
    xi = coords.to_xi(ref.params, x)

    def g(z):
        q = coords.q_from_xi13(ref.params, z[0], z[2], q2_guess=x[1])
        return z[1] / coords.d11(ref.params, q[1])

    eps = 1e-6
    fd = [(g(xi + eps * e) - g(xi - eps * e)) / (2 * eps) for e in np.eye(4)[:3]]
    np.testing.assert_allclose(errordyn.mu(ref.params, x), fd, rtol=1e-7)


def test_error_matrices_and_controllability():
    mu = np.array([[0.5, 1.3, -0.1], [1.0, -1.0, 1.0]])
    A = errordyn.error_matrices(mu)
    assert A.shape == (2, 4, 4)
    np.testing.assert_array_equal(A[0, 0], [0.5, 1.3, -0.1, 0.0])
    for Ai, c in zip(A, errordyn.controllability(mu)):
        ctrb = np.hstack([np.linalg.matrix_power(Ai, k) @ errordyn.B_ERR for k in range(4)])
        assert (np.linalg.matrix_rank(ctrb) == 4) == (abs(c) > 1e-12)
    # jax in, jax out
    assert isinstance(errordyn.error_matrices(jnp.asarray(mu)), jax.Array)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"a": -0.1}, "a must be"), ({"a": 1.0}, "a must be"), ({"T": 0.0}, "T must be positive")],
)
def test_bad_step_raises(kwargs, message):
    with pytest.raises(R.ReferenceStepError, match=message):
        R.pseudo_passive_step(**kwargs)


def test_other_parameters_and_steps_are_mirror_symmetric():
    p = Params(m1=3.0, m2=1.2, l1=0.4, l2=0.35, I1=0.2, I2=0.05)
    ref = R.pseudo_passive_step(p, a=0.3, T=0.5, n_steps=2048)
    np.testing.assert_allclose(ref.x[-1, :2], [0.3, np.pi - 0.6], rtol=0, atol=1e-8)
    np.testing.assert_allclose(ref.x[-1, 2:], ref.x[0, 2:], rtol=0, atol=1e-8)
    assert DEFAULT_PARAMS != p
