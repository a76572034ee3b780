"""Vertex LMIs by working set (jaxacro.activeset) against the full problems of jaxacro.lmi.

Independent references: the full design / projector of jaxacro.lmi (cvxpy) on every vertex (the
same K to 1e-6 relative), scipy's generalised symmetric eigensolver for the residuals, and numpy's
eigenvalues / least squares for the direct conic path.
"""

import numpy as np
import pytest
import scipy.linalg as sla

from jaxacro import activeset as AS
from jaxacro import lmi, polytopes
from jaxacro import reference as R
from jaxacro.errordyn import B_ERR, error_matrices
from jaxacro.errors import InputError, Status


@pytest.fixture(scope="module")
def hull(paper_ref):
    """The hull of 60 samples of μ(t) (all of them vertices: a small stand-in for the 279)."""
    _, mu = R.mu_samples(paper_ref, n=60)
    return polytopes.hull(mu), mu


@pytest.fixture(scope="module")
def full_h2(hull):
    return lmi.h2(hull[0].vertices).require()


def test_residuals_are_generalised_eigenvalues(full_h2, hull):
    v = hull[0].vertices
    Q, Y = full_h2.Q, full_h2.Y
    K = 1.3 * full_h2.K  # a gain that violates some vertices
    r = AS.vertex_residuals(Q, K @ Q, v, rhs=1.0)
    d = np.sqrt(np.diag(Q))
    for i in (0, 17, len(v) - 1):
        A = error_matrices(v[i : i + 1])[0]
        L = A @ Q + B_ERR @ (K @ Q)[None]
        L = (L + L.T + np.eye(4)) / np.outer(d, d)
        want = sla.eigh(L, Q / np.outer(d, d), eigvals_only=True)[-1]
        np.testing.assert_allclose(r[i], want, rtol=1e-9, atol=1e-12)
    assert np.max(AS.vertex_residuals(Q, Y, v)) < 1e-7  # the full optimum: feasible
    assert np.max(r) > 1e-3  # the scaled gain is not


def test_conic_solve_against_numpy():
    """λmax of a symmetric 5×5 matrix as an SDP (min t s.t. tI − M ⪰ 0; every off-diagonal
    entry matters, so a wrong triangle order or scaling fails), a least-squares problem with
    an equality-defined residual and a second-order cone, and an infeasible LMI."""
    rng = np.random.default_rng(0)
    M = rng.normal(size=(5, 5))
    M = M + M.T
    sol = AS.conic_solve(np.ones(1), [(-M[None], np.eye(5)[None, None])])
    assert sol.status is Status.OPTIMAL
    np.testing.assert_allclose(sol.x[0], np.linalg.eigvalsh(M)[-1], rtol=1e-7, atol=1e-8)
    # min ‖Cx − d‖₂ as (t, Cx − d) in the second-order cone, and as uᵀu with u = Cx − d
    C, dv = rng.normal(size=(6, 3)), rng.normal(size=6)
    want = np.linalg.lstsq(C, dv, rcond=None)[0]
    soc = (np.r_[np.c_[np.zeros((1, 3)), -1.0], np.c_[-C, np.zeros((6, 1))]], np.r_[0.0, -dv])
    x1 = AS.conic_solve(np.r_[np.zeros(3), 1.0], [], soc=soc).x[:3]
    P = np.diag(np.r_[np.zeros(3), 2.0 * np.ones(6)])
    x2 = AS.conic_solve(np.zeros(9), [], P=P, eq=(np.c_[-C, np.eye(6)], -dv)).x[:3]
    np.testing.assert_allclose(x1, want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(x2, want, rtol=1e-6, atol=1e-7)
    bad = AS.conic_solve(np.ones(1), [(-np.eye(2)[None], np.zeros((1, 1, 2, 2)))])
    assert bad.status is Status.INFEASIBLE and bad.x is None


def test_h2_by_working_set_is_the_full_design(full_h2, hull):
    poly, mu = hull
    res = AS.h2(poly.vertices)
    np.testing.assert_allclose(res.result.K, full_h2.K, rtol=1e-6, atol=0)
    # the full problem on the working set's path (every vertex from the start): the same K
    every = AS.h2(poly.vertices, seed=np.arange(poly.vertices.shape[0]))
    np.testing.assert_allclose(every.result.K, full_h2.K, rtol=1e-6, atol=0)
    np.testing.assert_allclose(res.result.objective, full_h2.objective, rtol=1e-7)
    assert res.active.size < poly.vertices.shape[0]
    # no vertex outside the working set is violated; inside it the residual is CLARABEL's own
    # (2.2e-7 with clarabel 0.11.1)
    assert res.history[-1][1] == 0 and res.max_residual < 1e-6
    assert lmi.certify(res.result.K, poly.vertices, mu, Q=res.result.Q).certified
    assert res.result.n_vertices == poly.vertices.shape[0]


def test_min_norm_by_working_set_is_the_full_design(hull):
    v = hull[0].vertices
    full = lmi.quadratic_stabilisation(v, "min_norm").require()
    res = AS.quadratic_min_norm(v)
    np.testing.assert_allclose(res.result.K, full.K, rtol=1e-5, atol=0)
    np.testing.assert_allclose(res.result.objective, full.objective, rtol=1e-6)


def test_projector_by_working_set(full_h2, hull):
    poly, mu = hull
    v = poly.vertices
    full = lmi.Projector(v, full_h2.Q, full_h2.Y, samples=mu, polish=True)
    raw = lmi.Projector(v, full_h2.Q, full_h2.Y, samples=mu)
    # a third, independent solve: CLARABEL at tighter tolerances, then polished
    tight = dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11, max_iter=400)
    third = lmi.Projector(v, full_h2.Q, full_h2.Y, solver_opts=tight, polish=True)
    act = AS.ActiveSetProjector(v, full_h2.Q, full_h2.Y, samples=mu)
    every = AS.ActiveSetProjector(v, full_h2.Q, full_h2.Y, samples=mu, every_vertex=True)
    rng = np.random.default_rng(3)
    scales = (1.25 * (1 + rng.normal(scale=0.03, size=4)), np.array([1.0, 1.0, 0.3, 0.3]))
    for scale in scales:  # targets that no Q certifies (the projection must move them)
        K_t = full_h2.K * scale
        a = full.project(K_t, force_sdp=True)
        b = act.project(K_t, force_sdp=True)
        c = third.project(K_t, force_sdp=True)
        r = raw.project(K_t, force_sdp=True)
        assert a.distance > 1e-3 and b.distance > 1e-3  # the targets needed a move
        assert act.lmi_slack(b.K, b.Q) > -1e-9  # every vertex LMI holds
        assert act.certify(b.K, b.Q).certified
        # the same K as the full problem, and as the independent solve: the polished answers
        # agree far below CLARABEL's own accuracy in K (the objective is flat in K)
        np.testing.assert_allclose(b.K, a.K, rtol=1e-6, atol=0)
        np.testing.assert_allclose(c.K, a.K, rtol=1e-6, atol=0)
        np.testing.assert_allclose(r.K, a.K, rtol=1e-2, atol=0)
        e = every.project(K_t, force_sdp=True)  # the full problem on the working set's path
        np.testing.assert_allclose(e.K, a.K, rtol=1e-6, atol=0)
        assert act.active.size < every.active.size == v.shape[0]
        oa, ob, orw = (act.objective(K_t, x.K, x.Q) for x in (a, b, r))
        np.testing.assert_allclose(ob, oa, rtol=1e-6, atol=0)  # the polish's gap bound
        assert oa <= orw * (1 + 1e-9)  # polishing does not lose against CLARABEL's answer
    assert act.active.size < v.shape[0]
    # a target already certified by the current Q comes back unchanged, without an SDP
    same = act.project(b.K, b.Q)
    assert not same.sdp and np.array_equal(same.K, b.K)


def test_polish_is_not_for_extra_constraints(full_h2, hull):
    with pytest.raises(InputError, match="polish"):
        lmi.Projector(hull[0].vertices, full_h2.Q, full_h2.Y, extra=lambda q, y, b: [], polish=True)


def test_bad_input(hull):
    v = hull[0].vertices
    with pytest.raises(InputError, match="seed"):
        AS.h2(v, seed=[v.shape[0] + 3])
    with pytest.raises(InputError, match="vertices"):
        AS.vertex_residuals(np.eye(4), np.ones(4), np.ones((3, 2)))
    with pytest.raises(InputError, match="add"):
        AS.h2(v, add=0)
    with pytest.raises(InputError, match="seed"):
        AS.ActiveSetProjector(v, np.eye(4), np.ones(4), seed=[-1])
    with pytest.raises(InputError, match="margin"):
        AS.ActiveSetProjector(v, np.eye(4), np.ones(4), margin=0.0)


def test_projector_solves_when_the_given_q_does_not_certify_the_target(full_h2, hull):
    """The shortcut (return the target unchanged, no SDP) is only for a target the given Q
    certifies: with the design's Q and a target no Q certifies (K·(1, 1, 0.3, 0.3), as above;
    the numpy certificate refuses it), the projector solves, and its answer is certified."""
    poly, mu = hull
    act = AS.ActiveSetProjector(poly.vertices, full_h2.Q, full_h2.Y, samples=mu)
    K_t = full_h2.K * np.array([1.0, 1.0, 0.3, 0.3])
    assert not act.certify(K_t, full_h2.Q).certified
    p = act.project(K_t, full_h2.Q)
    assert p.sdp and p.distance > 1e-3
    assert act.certify(p.K, p.Q).certified
