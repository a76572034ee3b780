"""The certificate (lmi.certify) at the boundary of its claim: margins with a known answer.

For a closed loop A_cl = A(μ) + BK and any γ with A_cl + γ/2·I Hurwitz, the Lyapunov equation

    (A_cl + γ/2 I)ᵀ P + P (A_cl + γ/2 I) = −w wᵀ        (rank one, (A_cl, wᵀ) observable)

gives P ≻ 0 with A_clᵀP + PA_cl = −γP − w wᵀ: the generalised eigenvalues of
(A_clᵀP + PA_cl, P) are −γ − λ(w wᵀ, P), the largest exactly −γ (w's null space). So the
certificate's margin (the decay rate of V = eᵀPe, lmi.Certificate) must be exactly γ, and a gain
with γ = −1e-3 (a P for which the Lyapunov inequality fails by 1e-3) must be rejected.
"""

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.signal import place_poles

from jaxacro import lmi
from jaxacro.errordyn import B_ERR, error_matrices
from jaxacro.errors import InputError

# Vertices (μ1, μ2, μ3) of the size met along the default step (docs/method.md §4); the
# certificate does not care where they come from.
MU = np.array([[1.99986, 1.29662, 0.19900], [-1.99986, 1.53516, -0.19900], [0.3, 1.4, 0.05]])
POLES = np.array([-2.0, -3.0, -4.0, -5.0])


def certify(K, vertices, samples=None, *, P=None, Q=None):
    """Call site of the certificate (one place to adapt if its signature changes)."""
    return lmi.certify(K, vertices, samples, Q=Q, P=P)


def _gain(mu, poles=POLES):
    """K (u = K e) placing the closed-loop poles of A(μ) + BK (scipy, independent of lmi)."""
    return -place_poles(error_matrices(mu), B_ERR, poles).gain_matrix[0]


def _p_with_margin(Acl, gamma, seed=0):
    """P ≻ 0 with A_clᵀP + PA_cl = −γP − w wᵀ (scipy's Lyapunov solver)."""
    w = np.random.default_rng(seed).standard_normal(4)
    As = Acl + 0.5 * gamma * np.eye(4)
    P = sla.solve_continuous_lyapunov(As.T, -np.outer(w, w))
    P = 0.5 * (P + P.T)
    assert np.min(np.linalg.eigvalsh(P)) > 0
    return P


@pytest.mark.parametrize("gamma", [0.5, 1e-2, 1e-3, -1e-3, -1e-2, -0.5])
def test_margin_is_exact_for_a_known_answer(gamma):
    K = _gain(MU[0])
    Acl = error_matrices(MU[0]) + B_ERR @ K[None]
    P = _p_with_margin(Acl, gamma)
    c = certify(K, MU[:1], P=P)
    np.testing.assert_allclose(c.margin, gamma, rtol=1e-6, atol=1e-9)
    assert c.certified == (gamma > 0)
    # the same through Q = P⁻¹
    cq = certify(K, MU[:1], Q=np.linalg.inv(P))
    np.testing.assert_allclose(cq.margin, gamma, rtol=1e-6, atol=1e-9)
    assert cq.certified == (gamma > 0)
    # max_eig is the plain quantity λmax(A_clᵀP + PA_cl) with P as given
    M = Acl.T @ P + P @ Acl
    lam = np.linalg.eigvalsh(0.5 * (M + M.T))
    np.testing.assert_allclose(c.max_eig, lam[-1], rtol=1e-8, atol=1e-13 * np.abs(lam).max())


def test_gain_failing_by_1e3_is_rejected_for_any_p():
    """A gain that leaves the closed loop unstable by 1e-3 (pole at +1e-3): no P certifies it."""
    K_bad = _gain(MU[0], np.array([1e-3, -3.0, -4.0, -5.0]))
    K_good = _gain(MU[0], np.array([-1e-3, -3.0, -4.0, -5.0]))
    Acl = error_matrices(MU[0]) + B_ERR @ K_good[None]
    P = _p_with_margin(Acl, 1e-3)  # certifies K_good with margin exactly 1e-3
    assert certify(K_good, MU[:1], P=P).certified
    c = certify(K_bad, MU[:1], P=P)
    assert not c.certified and c.margin < 0
    # for the eigenvector v of the pole +1e-3: vᵀMv = 2e-3 vᵀPv, so margin ≤ −2e-3
    assert c.margin <= -2e-3 * (1 - 1e-6)
    assert c.margin > -1.0  # it fails by a small amount: a check accepting margin > −1 would pass
    assert lmi.lyapunov_for_gain(K_bad, MU[:1]) is None


def _independent_margin(K, mus, P):
    """−max generalised eigenvalue of (A_clᵀP + PA_cl, P) over the μ's (scipy.linalg.eigh)."""
    out = []
    for A in error_matrices(np.atleast_2d(mus)):
        Acl = A + B_ERR @ K[None]
        M = Acl.T @ P + P @ Acl
        out.append(-sla.eigh(0.5 * (M + M.T), P, eigvals_only=True)[-1])
    return np.array(out)


def test_margin_is_the_worst_over_vertices_and_samples():
    K = _gain(MU[2])
    Acl = error_matrices(MU[2]) + B_ERR @ K[None]
    P = _p_with_margin(Acl, 1.0, seed=3)
    want = _independent_margin(K, MU, P)
    c = certify(K, MU[:2], MU[2:], P=P)
    np.testing.assert_allclose(c.worst_vertex, want[:2].min(), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(c.worst_sample, want[2], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(c.margin, want.min(), rtol=1e-8, atol=1e-10)
    assert c.n_checked == 3
    assert c.certified == (want.min() > 0)
    # a failing sample alone makes the whole certificate fail
    bad = MU[2] + np.array([0.0, 0.0, 50.0])
    wb = _independent_margin(K, bad, P)[0]
    assert wb < 0
    c2 = certify(K, MU[2:], bad[None], P=P)
    assert not c2.certified
    np.testing.assert_allclose(c2.worst_sample, wb, rtol=1e-8)


def test_indefinite_p_is_refused():
    K = _gain(MU[0])
    P = np.diag([1.0, 1.0, 1.0, -1e-6])
    with pytest.raises(InputError, match="positive definite"):
        certify(K, MU[:1], P=P)
