"""End to end: the nonlinear closed loop (rollout on the Acrobot) against the linear LTV error
system de = (A(μ(t)) + B K) e of paper (48), integrated independently by scipy.

For a small initial error δ the two must agree to O(δ) relative: this ties the closed form of μ(t),
the linearising transform, the reference and the rollout's control law together.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from jaxacro import errordyn
from jaxacro import reference as R
from jaxacro import rollout as RO


@pytest.fixture(scope="module")
def setup():
    ref = R.pseudo_passive_step()
    # an LQR gain of the error system frozen at μ(T/2): stabilising, independent of the LMI layer
    _, mu = R.mu_samples(ref, 3)
    A = errordyn.error_matrices(mu[1])
    B = errordyn.B_ERR
    P = solve_continuous_are(A, B, np.eye(4), np.eye(1) * 1e-4)
    K = -(B.T @ P) / 1e-4
    return ref, K.ravel()


def _linear_errors(ref, K, e0, t_eval):
    # μ(t) at the 4097 reference nodes, linearly interpolated (error ~1e-7, far below the test's)
    t_mu, mu = R.mu_samples(ref, ref.t.shape[0])
    BK = errordyn.B_ERR @ K[None]

    def f(t, e):
        m = [np.interp(t, t_mu, mu[:, j]) for j in range(3)]
        return (errordyn.error_matrices(np.array(m)) + BK) @ e

    sol = solve_ivp(f, (0.0, ref.T), e0, method="DOP853", rtol=1e-11, atol=1e-14, t_eval=t_eval)
    assert sol.success
    return sol.y.T


@pytest.mark.parametrize("delta", [(1e-4, -1e-4), (2e-4, 1e-4)])
def test_small_errors_follow_the_linear_error_system(setup, delta):
    ref, K = setup
    x0 = RO.initial_state(ref, delta)
    traj = RO.rollout(ref.params, ref, jnp.asarray(K), x0)
    assert not bool(traj.flags.failed)
    idx = np.arange(0, traj.t.shape[0], 128)
    e_nl = np.asarray(traj.e)[idx]
    e_lin = _linear_errors(ref, K, np.asarray(traj.e[0]), np.asarray(traj.t)[idx])
    scale = np.abs(e_lin).max()
    # second-order terms: relative deviation O(|δ|) ≈ 1e-4 with a modest constant
    assert np.abs(e_nl - e_lin).max() / scale < 2e-3


def test_deviation_from_linear_scales_quadratically(setup):
    """Halving δ halves the relative deviation (the remainder is quadratic in δ)."""
    ref, K = setup
    devs = []
    for d in (4e-3, 2e-3):
        traj = RO.rollout(ref.params, ref, jnp.asarray(K), RO.initial_state(ref, (d, d)))
        idx = np.arange(0, traj.t.shape[0], 256)
        e_lin = _linear_errors(ref, K, np.asarray(traj.e[0]), np.asarray(traj.t)[idx])
        devs.append(np.abs(np.asarray(traj.e)[idx] - e_lin).max() / np.abs(e_lin).max())
    np.testing.assert_allclose(devs[0] / devs[1], 2.0, rtol=0.1)
