"""LMI designs (docs/method.md §6, paper (48)–(54)): independent references, the certificate,
the projector."""

import numpy as np
import pytest

from jaxacro import lmi, polytopes
from jaxacro.errordyn import controllability, error_matrices

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate")


@pytest.fixture(scope="module")
def mu(paper_mu):
    return paper_mu  # μ(t) of the default step at 279 samples (tests/conftest.py)


@pytest.fixture(scope="module")
def box(mu):
    return polytopes.box(mu)


@pytest.fixture(scope="module")
def h2_box(box):
    return lmi.h2(box.vertices).require()


@pytest.mark.parametrize("idx", [0, 139, 278])
def test_h2_single_vertex_equals_lqr(mu, idx):
    """One vertex: the H2 LMI optimum is the LQR gain of the CARE (scipy), W_x = I, W_u = 1."""
    v = mu[idx]
    res = lmi.h2(v[None]).require()
    K_lqr, P = lmi.lqr(error_matrices(v))
    # norm-relative: K1 ≈ −0.017 is small next to ‖K‖ ≈ 3.8
    assert np.linalg.norm(res.K - K_lqr) <= 1e-5 * np.linalg.norm(K_lqr)
    # optimal cost trace(P) (white noise on every state) equals the LMI objective
    np.testing.assert_allclose(res.objective, np.trace(P), rtol=1e-6)


def test_h2_single_vertex_weighted(mu):
    wx = np.diag([4.0, 1.0, 0.5, 0.1])
    res = lmi.h2(mu[50][None], wx=wx, wu=0.3).require()
    K_lqr, _ = lmi.lqr(error_matrices(mu[50]), wx, 0.3)
    assert np.linalg.norm(res.K - K_lqr) <= 1e-5 * np.linalg.norm(K_lqr)


def test_h2_box_matches_polished_and_is_certified(box, mu, h2_box):
    pol = lmi.polish_h2(h2_box, box.vertices)
    np.testing.assert_allclose(h2_box.K, pol.K, rtol=1e-5)
    c = lmi.certify(h2_box.K, box.vertices, mu, Q=h2_box.Q)
    assert c.certified and c.margin > 0 and c.max_eig < 0


def test_quadratic_stabilisation_certified(box, mu):
    for obj in ("min_norm", "feasibility"):
        res = lmi.quadratic_stabilisation(box.vertices, objective=obj).require()
        c = lmi.certify(res.K, box.vertices, mu, Q=res.Q)
        assert c.certified, obj
        assert np.min(np.linalg.eigvalsh(res.Q)) >= 1.0 - 1e-6  # scale Q ⪰ I


def test_certificate_rejects_destabilising_gain(box, mu, h2_box):
    c = lmi.certify(-h2_box.K, box.vertices, mu, Q=h2_box.Q)
    assert not c.certified and c.margin < 0
    # and no other P rescues it
    assert lmi.lyapunov_for_gain(-h2_box.K, box.vertices) is None


def _uncontrollable_box(mu):
    """A box that reaches μ1μ3 + μ2 < 0 with μ1 > 0 (an unstable uncontrollable mode)."""
    lo, hi = mu.min(0), mu.max(0)
    samples = np.array([lo, hi, [hi[0], lo[1], -1.0], [lo[0], hi[1], 1.0]])
    b = polytopes.box(samples)
    assert np.min(controllability(b.vertices)) < 0
    return b


def test_box_with_uncontrollable_point_is_infeasible(mu):
    b = _uncontrollable_box(mu)
    for res in (lmi.quadratic_stabilisation(b.vertices), lmi.h2(b.vertices)):
        assert res.status == "infeasible"
        assert res.K is None and res.Q is None
        with pytest.raises(lmi.LMIInfeasibleError):
            res.require()


def test_certificate_rejects_gain_on_infeasible_box(mu, h2_box):
    b = _uncontrollable_box(mu)
    c = lmi.certify(h2_box.K, b.vertices, mu, Q=h2_box.Q)
    assert not c.certified
    assert lmi.lyapunov_for_gain(h2_box.K, b.vertices) is None


def test_lyapunov_for_gain_then_certify(box, mu, h2_box):
    Q = lmi.lyapunov_for_gain(h2_box.K, box.vertices)
    assert Q is not None
    assert lmi.certify(h2_box.K, box.vertices, mu, Q=Q).certified
    # the P form of the certificate agrees
    P = np.linalg.inv(Q)
    assert lmi.certify(h2_box.K, box.vertices, mu, P=0.5 * (P + P.T)).certified


def test_h2_norm_order(mu):
    """H2 over a smaller polytope costs less: box > prism (paper Table 1)."""
    n = {}
    for name, poly in (("box", polytopes.box(mu)), ("prism", polytopes.prism(mu))):
        n[name] = np.linalg.norm(lmi.h2(poly.vertices).require().K)
    assert n["box"] > n["prism"]


def test_bad_inputs():
    with pytest.raises(ValueError, match="vertices"):
        lmi.h2(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="wu"):
        lmi.h2(np.ones((1, 3)), wu=0.0)
    with pytest.raises(ValueError, match="objective"):
        lmi.quadratic_stabilisation(np.ones((1, 3)), objective="fastest")


@pytest.fixture(scope="module")
def projector(box, mu, h2_box):
    return lmi.Projector(box.vertices, h2_box.Q, h2_box.Y, margin=2e-3, samples=mu)


def test_projector_fixed_point(projector, h2_box):
    """A target the vertex LMIs certify is its own projection (to solver tolerance)."""
    p = projector.project(h2_box.K, force_sdp=True)
    assert p.sdp and p.status.ok
    np.testing.assert_allclose(p.K, h2_box.K, rtol=1e-5)
    assert p.distance < 1e-5


def test_projector_keeps_a_target_that_another_Q_certifies(projector, box, h2_box):
    """3·K is not certified by the start's Q but by some other Q: it is mapped to itself."""
    K_t = 3.0 * h2_box.K
    assert projector.lmi_slack(K_t, h2_box.Q) < 0
    assert lmi.lyapunov_for_gain(K_t, box.vertices) is not None
    p = projector.project(K_t, h2_box.Q)
    assert p.sdp and p.distance < 1e-5
    np.testing.assert_allclose(p.K, K_t, rtol=1e-5)


@pytest.mark.parametrize("factor", [-1.0, 0.3, (1.5, 0.5, 1.0, 2.0)])
def test_projector_meets_its_margin(projector, box, mu, h2_box, factor):
    """A target outside the certified set is projected onto its boundary: the projected gain is
    certified (numpy, solver-independent) with the stated decay rate γ, to the SDP solver's
    tolerance, and the image is a fixed point."""
    K_t = h2_box.K * np.asarray(factor)
    assert lmi.lyapunov_for_gain(K_t, box.vertices) is None  # outside the set
    p = projector.project(K_t, h2_box.Q)
    assert p.sdp and p.distance > 0
    c = lmi.certify(p.K, box.vertices, mu, Q=p.Q)
    assert c.certified
    np.testing.assert_allclose(c.margin, projector.margin, rtol=2.5e-2, atol=0)
    assert c.margin >= projector.margin - 5e-5
    assert projector.lmi_slack(p.K, p.Q) > -5e-5  # the same quantity, as the SDP sees it
    np.testing.assert_allclose(projector.project(p.K, force_sdp=True).K, p.K, rtol=1e-4)


def test_projector_extra_constraints(box, h2_box):
    """The hook adds convex constraints in the scaled variables: here Q̃ ⪰ 0.01 I, which the
    plain projection of 0.3·K violates (it stops at Q̃'s floor q_min = 1e-4)."""

    def extra(Qt, Yh, basis):
        return [Qt >> 0.01 * np.eye(4)]

    plain = lmi.Projector(box.vertices, h2_box.Q, h2_box.Y)
    hooked = lmi.Projector(box.vertices, h2_box.Q, h2_box.Y, extra=extra)
    assert len(hooked._prob.constraints) == len(plain._prob.constraints) + 1
    for proj, lo, hi in ((plain, 0.0, 0.01), (hooked, 0.01 - 1e-8, np.inf)):
        p = proj.project(0.3 * h2_box.K)
        lam = np.min(np.linalg.eigvalsh(proj.basis.to_scaled(p.Q, np.zeros(4))[0]))
        assert lo <= lam < hi
        assert proj.certify(p.K, p.Q).certified


def test_projector_bad_input(box, h2_box):
    with pytest.raises(ValueError, match="margin"):
        lmi.Projector(box.vertices, h2_box.Q, h2_box.Y, margin=0.0)
    proj = lmi.Projector(box.vertices, h2_box.Q, h2_box.Y)
    with pytest.raises(ValueError, match="finite"):
        proj.project(np.array([np.nan, 0, 0, 0]))


def test_basis_round_trip(h2_box):
    b = lmi.Basis.of(h2_box.Q, h2_box.Y)
    Qt, Yh = b.to_scaled(h2_box.Q, h2_box.Y)
    np.testing.assert_allclose(np.diag(Qt), 1.0, rtol=1e-14)
    assert np.max(np.abs(Yh)) == pytest.approx(1.0, rel=1e-14)
    Q, Y = b.from_scaled(Qt, Yh)
    np.testing.assert_allclose(Q, h2_box.Q, rtol=1e-14, atol=0)
    np.testing.assert_allclose(Y, h2_box.Y, rtol=1e-14, atol=0)
    A = error_matrices(np.array([0.3, 1.4, -0.1]))
    np.testing.assert_allclose(b.similar(A), np.diag(1 / b.d) @ A @ np.diag(b.d), rtol=1e-14)


def test_whitened_max_eig_is_the_generalised_eigenvalue():
    """max λ of M v = λ S v against scipy's generalised symmetric eigensolver."""
    import scipy.linalg as sla

    rng = np.random.default_rng(1)
    G = rng.normal(size=(4, 4))
    S = G @ G.T + 0.1 * np.eye(4)
    M = rng.normal(size=(3, 4, 4))
    M = M + np.swapaxes(M, -1, -2)
    ref = [sla.eigh(m, S, eigvals_only=True)[-1] for m in M]
    np.testing.assert_allclose(lmi.whitened_max_eig(M, S), ref, rtol=1e-10)


def test_status_messages():
    from jaxacro.errors import LMIInfeasibleError, LMISolverError, Status

    assert Status.INFEASIBLE == "infeasible" and f"{Status.OPTIMAL}" == "optimal"
    assert json_dumps(Status.SOLVER_ERROR) == '"solver_error"'
    assert Status.OPTIMAL.ok and Status.OPTIMAL_INACCURATE.ok and not Status.INFEASIBLE.ok
    assert Status.INFEASIBLE.error is LMIInfeasibleError
    assert Status.SOLVER_ERROR.error is LMISolverError
    assert "max_iter" in Status.SOLVER_ERROR.message
    with pytest.raises(LMIInfeasibleError, match="smaller polytope"):
        Status.INFEASIBLE.raise_for("design")


def json_dumps(x):
    import json

    return json.dumps(x)
