"""End to end: the nonlinear closed loop (rollout on the Acrobot) against the linear LTV error
system de = (A(μ(t)) + B K) e of paper (48), integrated independently by scipy; and μ itself,
closed form against automatic and finite differences.

For a small initial error δ the two must agree to O(δ) relative (the remainder is quadratic in
the error): this ties the closed form of μ(t), the linearising transform, the reference and the
rollout's control law together. Bounds are scaled to what is measured, so that a 1% error in μ1
(measured relative deviation 1.5e-4) or a sign flip of μ3 (3.7e-3) fails by a wide margin.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from jaxacro import coords, errordyn
from jaxacro import reference as R
from jaxacro import rollout as RO
from jaxacro.model import DEFAULT_PARAMS, Params

# relative deviation ‖e_nl − e_lin‖∞ / ‖e_lin‖∞ at δ = (d, −d): measured 0.0431·d (d = 5e-5 … 4e-4)
DEV_PER_DELTA = 0.06


@pytest.fixture(scope="module")
def setup(paper_ref):
    ref = paper_ref  # R.pseudo_passive_step() (tests/conftest.py)
    # an LQR gain of the error system frozen at μ(T/2): stabilising, independent of the LMI layer
    _, mu = R.mu_samples(ref, 3)
    A = errordyn.error_matrices(mu[1])
    B = errordyn.B_ERR
    P = solve_continuous_are(A, B, np.eye(4), np.eye(1) * 1e-4)
    K = -(B.T @ P) / 1e-4
    mu_t = jax.jit(lambda t: errordyn.mu(ref.params, R.reference_state(ref, t)))
    return ref, K.ravel(), mu_t


def _nonlinear_errors(ref, K, delta):
    """Call site of the rollout: node times (N+1,) and errors ξ(x) − ξ_ref (N+1, 4)."""
    traj = RO.rollout(ref.params, ref, jnp.asarray(K), RO.initial_state(ref, delta))
    assert not bool(traj.flags.failed)
    return np.asarray(traj.t), np.asarray(traj.e)


def _linear_errors(mu_t, K, e0, T, t_eval):
    """de = (A(μ(t)) + BK) e by DOP853, μ(t) evaluated exactly at every solver time."""
    BK = errordyn.B_ERR @ K[None]

    def f(t, e):
        return (errordyn.error_matrices(np.asarray(mu_t(t))) + BK) @ e

    sol = solve_ivp(f, (0.0, T), e0, method="DOP853", rtol=1e-12, atol=1e-16, t_eval=t_eval)
    assert sol.success
    return sol.y.T


def _deviation(setup, delta):
    """(max |e_nl − e_lin|, max |e_lin|) on every 64th node."""
    ref, K, mu_t = setup
    t, e = _nonlinear_errors(ref, K, delta)
    idx = np.arange(0, t.shape[0], 64)
    e_lin = _linear_errors(mu_t, K, e[0], ref.T, t[idx])
    return np.abs(e[idx] - e_lin).max(), np.abs(e_lin).max()


@pytest.fixture(scope="module")
def deviations(setup):
    return {d: _deviation(setup, (d, -d)) for d in (1e-4, 5e-5)}


def test_small_errors_follow_the_linear_error_system(setup, deviations):
    for d, (dev, scale) in deviations.items():
        assert dev / scale < DEV_PER_DELTA * d, (d, dev / scale)
    # another direction of the initial error (measured 0.0083·d)
    dev, scale = _deviation(setup, (2e-4, 1e-4))
    assert dev / scale < 0.012 * 2e-4, dev / scale


def test_deviation_from_linear_scales_quadratically(deviations):
    """Halving δ quarters the deviation (the remainder is quadratic in the error; measured 4.00):
    a wrong μ adds a deviation linear in δ, which only halves."""
    (d1, s1), (d2, s2) = deviations[1e-4], deviations[5e-5]
    np.testing.assert_allclose(s1 / s2, 2.0, rtol=1e-3)  # the linear part is linear
    np.testing.assert_allclose(d1 / d2, 4.0, rtol=0.05)


def _regular_states(p, n, seed):
    """States around the walking configurations with |s(q)| ≥ 0.5."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = np.array([rng.uniform(-0.7, 0.7), np.pi + rng.uniform(-1.2, 1.2)])
        if abs(float(coords.singularity(p, q))) >= 0.5:
            out.append(np.concatenate([q, rng.uniform(-8, 8, 2)]))
    return np.array(out)


@pytest.mark.parametrize(
    "p",
    [DEFAULT_PARAMS, Params(m1=3.0, m2=1.2, l1=0.4, l2=0.35, I1=0.2, I2=0.05)],
    ids=["default", "other"],
)
def test_mu_closed_form_autodiff_finite_differences(p):
    """μ = ∇(ξ2 / d11(φ2(ξ1, ξ3))) over (ξ1, ξ2, ξ3): closed form (paper (45)–(47)) against
    jax.grad through the Newton inverse and against central differences, at random states."""
    xs = _regular_states(p, 12, seed=7)
    closed = np.asarray(jax.vmap(lambda x: errordyn.mu(p, x))(xs))
    auto = np.asarray(jax.vmap(lambda x: errordyn.mu_autodiff(p, x))(xs))
    scale = np.abs(closed).max(axis=0)
    np.testing.assert_allclose(closed, auto, rtol=1e-10, atol=1e-12 * scale.max())

    @jax.jit
    def g(z, q2):
        q = coords.q_from_xi13(p, z[0], z[2], q2_guess=q2)
        return z[1] / coords.d11(p, q[1])

    eps = 1e-5
    for x, m in zip(xs, closed):
        xi = coords.to_xi(p, jnp.asarray(x))
        fd = [(g(xi + eps * e, x[1]) - g(xi - eps * e, x[1])) / (2 * eps) for e in np.eye(4)[:3]]
        np.testing.assert_allclose(m, fd, rtol=1e-7, atol=1e-9 * scale.max())
