"""Gains designed for the walking cycle (jaxacro.cycle, docs/cycle.md): the certificate re-checked
independently of the SDP and of check_cycle's own discretisation."""

import numpy as np
import pytest

from jaxacro import designs as D
from jaxacro.errordyn import B_ERR, error_matrices
from jaxacro.errordyn import mu as mu_of
from jaxacro.walking import certify, cycle, poincare
from jaxacro.walking import evidence as ev
from jaxacro.walking import gait as G
from jaxacro.walking.gait import gait_state

U_MAX = 10.0


@pytest.fixture(scope="module")
def setup():
    g = G.solve_gait(n_steps=256)
    _, mu = G.mu_samples(g, 100)
    K0 = np.asarray(D.build("h2-box", mu).K)
    c = cycle.build_cycle(g, U_MAX, K0, name="cycle-h2-box", evaluations=3)
    return g, K0, c.require()


def test_node_weights_interpolate_linearly():
    W = cycle.node_weights(16, 4)
    assert np.allclose(W.sum(axis=1), 1.0)
    P = np.arange(5.0)  # P_j = j: P(t_k) = k·4/16
    assert np.allclose(W @ P, np.arange(17) / 4)


def test_cycle_certificate_holds_along_mu_itself(setup):
    """(D) at dense samples of the real μ(t) (not the segment boxes), P(t) interpolated."""
    g, _, c = setup
    P, K, N = c.P, c.K, c.segments
    d = 1 / np.sqrt(np.diag(P[0]))
    D_, Di = np.diag(d), np.diag(1 / d)
    for t in np.linspace(0, g.T, 4 * N + 3)[1:-1]:
        j = min(int(t / g.T * N), N - 1)
        w = t / g.T * N - j
        Pt = (1 - w) * P[j] + w * P[j + 1]
        Pdot = (P[j + 1] - P[j]) / (g.T / N)
        A = error_matrices(np.asarray(mu_of(g.walker, gait_state(g, t)))) + B_ERR @ K[None]
        X = D_ @ (Pdot + A.T @ Pt + Pt @ A) @ D_
        assert np.max(np.linalg.eigvalsh(0.5 * (X + X.T))) < 0
    assert np.min(np.linalg.eigvalsh(Di @ np.linalg.inv(P[0]) @ Di)) > 0


def test_linearised_return_map_maps_the_boundary_of_r_into_lambda_squared_r(setup):
    g, _, c = setup
    pr = poincare.poincare(g, c.K)  # M three ways, ξ-error coordinates
    assert pr.rho_autodiff < 1 and pr.rho_autodiff == pytest.approx(c.rho, rel=1e-9)
    e = ev.sample_ellipsoid(c.P[0], 2000, 5, boundary=True)
    for M in (pr.M_autodiff, pr.M_linear):
        Me = e @ M.T
        V = np.einsum("bi,ij,bj->b", Me, c.P[0], Me)
        assert np.max(V) <= c.lam**2 * (1 + 1e-6)
    assert pr.rho_autodiff <= c.lam


def test_torque_stays_inside_the_limit_along_the_linearised_step(setup):
    """From e(0) on ∂R, e(t_k) = Φ(t_k, 0) e(0): the first-order torque excursion
    |(K + α_ref c) e(t_k)| stays below ū(t_k) at every node (from V non-increasing and (U))."""
    g, _, c = setup
    wm = certify.walking_model(g, U_MAX)
    Phis = certify.step_transitions(g, c.K)
    rows = certify.step_rows(c.K, Phis, wm)  # (K + α c(t_k)) Φ(t_k, 0) / ū(t_k)
    e = ev.sample_ellipsoid(c.P[0], 4000, 6, boundary=True)
    assert np.max(np.abs(e @ rows.T)) <= 1 + 1e-6
    # and the δ-box corners lie in R
    for corner in ([1, 1], [1, -1]):
        v = wm.J @ (c.radius_delta * np.array(corner))
        assert v @ c.P[0] @ v <= 1 + 1e-9


def test_state_metric_keeps_the_delta_radius(setup):
    g, _, c = setup
    assert ev.radius_delta(g, c.P_state) == pytest.approx(c.radius_delta, rel=1e-8)


def test_search_does_not_lose_the_start_gain_and_a_planted_error_fails_the_check(setup):
    g, K0, c = setup
    prob = cycle.cycle_problem(g, U_MAX, c.segments, c.lam)
    r0 = max(h[-1] for h in c.history[:1])
    assert c.radius_delta >= r0 > 0
    M = prob.wm.Xi @ certify.step_transitions(g, c.K)[-1]
    ok = cycle.check_cycle(c.P, c.K, prob, M, c.radius_delta)
    assert ok.certified
    # a larger region (P halved) saturates the torque; a claimed λ below ρ fails the impact
    assert not cycle.check_cycle(c.P * 0.5, c.K, prob, M, c.radius_delta).certified
    tight = prob._replace(lam=0.5 * c.rho)
    assert not cycle.check_cycle(c.P, c.K, tight, M, c.radius_delta).certified


def test_infeasible_lambda_is_reported_not_a_garbage_p(setup):
    g, K0, c = setup
    bad = cycle.build_cycle(g, U_MAX, K0, evaluations=0, lam=0.5 * c.rho_linear)
    assert bad.status in ("infeasible", "solver_error", "check_failed") and bad.P is None
    with pytest.raises(Exception, match="cycle design"):
        bad.require()
