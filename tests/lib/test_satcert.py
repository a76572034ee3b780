"""Saturation-aware certificates (jaxacro.satcert) against independent references.

Small sizes: the prism (6 vertices) and the box (8) instead of the hull, 4 plant simulations.
"""

import numpy as np
import pytest
import scipy.linalg as sla

from jaxacro import coords, polytopes, satcert
from jaxacro import reference as R
from jaxacro import rollout as ro
from jaxacro.errordyn import B_ERR, error_matrices
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

U_MAX = 10.0


@pytest.fixture(scope="module")
def setup(paper_ref):
    ref = paper_ref  # the session's default step (tests/conftest.py): compiled rollouts shared
    _, mu = R.mu_samples(ref, 129)
    return {
        "ref": ref,
        "mu": mu,
        "prism": polytopes.prism(mu).vertices,
        "box": polytopes.box(mu).vertices,
        "J": satcert.initial_error_map(ref),
        "sat": satcert.saturation_model(ref, U_MAX),
    }


@pytest.fixture(scope="module")
def certs(setup):
    """h2-box's linear and sector certificates on the prism (one solve each, shared)."""
    s = setup
    K = np.array(GAINS["h2-box"])
    lin = satcert.certify_linear(K, s["prism"], s["J"], s["sat"], samples=s["mu"])
    sec = satcert.certify_sector(K, s["prism"], s["J"], s["sat"], samples=s["mu"])
    return K, lin.require(), sec.require()


def test_initial_error_is_exactly_linear_in_delta(setup):
    """e(0) = ξ(x(0)) − ξ_ref(0) against J δ, for δ up to ±30% (ξ1, ξ3 depend on q only)."""
    ref, J = setup["ref"], setup["J"]
    rng = np.random.default_rng(1)
    for delta in rng.uniform(-0.3, 0.3, size=(5, 2)):
        x0 = ro.initial_state(ref, delta)
        e0 = np.asarray(coords.to_xi(DEFAULT_PARAMS, x0) - coords.to_xi(DEFAULT_PARAMS, ref.x[0]))
        np.testing.assert_allclose(e0, J @ delta, rtol=1e-12, atol=1e-12)
    assert np.all(J[[0, 2]] == 0)


def test_saturation_model_is_the_worst_case_over_the_step(setup):
    """ū against α = det Φ2 / det D and τ_ref recomputed pointwise at a few nodes."""
    ref, sat = setup["ref"], setup["sat"]
    i = int(np.argmin(np.abs(sat.t - sat.t_worst)))
    x = ref.x[i]
    a = float(coords.alpha(DEFAULT_PARAMS, x))
    tau = float(R.pseudo_passive_torque(DEFAULT_PARAMS, x))
    np.testing.assert_allclose(sat.w_limit, abs(a) * (U_MAX - abs(tau)), rtol=1e-12, atol=0)
    for j in (0, len(sat.t) // 3, len(sat.t) - 1):
        xj = ref.x[j]
        aj = float(coords.alpha(DEFAULT_PARAMS, xj))
        tj = float(R.pseudo_passive_torque(DEFAULT_PARAMS, xj))
        assert sat.w_limit <= abs(aj) * (U_MAX - abs(tj)) * (1 + 1e-12)


def test_linear_certificate_against_direct_numpy(setup, certs):
    """The radius and inclusion recomputed from P alone; the optimum beats every Lyapunov shape.

    For a fixed shape P0 whose V decays at the rate (any Lyapunov solution of the closed loops),
    the best scaling c·P0 has E exactly touching |Ke| = ū, so r(P0) = ū / sqrt(K P0⁻¹ Kᵀ ·
    max_c (Jc)ᵀP0(Jc)) in closed form; the SDP optimises over all shapes, so its r is at least
    that, and at its own P the same closed form reproduces it (the inclusion is active).
    """
    s = setup
    K, lin, _ = certs
    P, J, ub = lin.P, s["J"], s["sat"].w_limit
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=float)

    def closed_form(P0):
        kpk = K @ np.linalg.solve(P0, K)
        return ub / np.sqrt(kpk * max(float(v @ P0 @ v) for v in (J @ corners.T).T))

    np.testing.assert_allclose(lin.radius, closed_form(P), rtol=1e-5, atol=0)
    # brute force: the largest |K e| over points on the boundary of E is ū (up to sampling)
    L = np.linalg.cholesky(P)
    u = np.random.default_rng(0).normal(size=(20000, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    e = np.linalg.solve(L.T, u.T).T  # eᵀPe = 1
    ke = np.abs(e @ K)
    assert ke.max() <= ub * (1 + 1e-9) and ke.max() >= 0.9 * ub
    # corners inside E, strictly
    q = [lin.radius**2 * float(v @ P @ v) for v in (J @ corners.T).T]
    assert max(q) < 1.0
    # vertex decay by plain eigenvalues in the unit-diagonal basis of P
    t = 1 / np.sqrt(np.diag(P))
    for A in error_matrices(s["prism"]) + B_ERR @ K[None]:
        M = A.T @ P + P @ A + lin.rate * P
        assert np.max(np.linalg.eigvalsh(M * np.outer(t, t))) < 0
    # optimality against Lyapunov shapes of the worst and of every vertex
    for A in error_matrices(s["prism"]) + B_ERR @ K[None]:
        P0 = sla.solve_continuous_lyapunov((A + 0.5 * lin.rate * np.eye(4)).T, -np.eye(4))
        if satcert.check(K, P0, s["prism"], J, s["sat"], lin.rate, 0.0).rate_vertices > lin.rate:
            assert lin.radius >= closed_form(P0) * (1 - 1e-6)


def test_sector_certificate_rechecked_by_eigenvalues_and_pointwise(setup, certs):
    """The 5×5 vertex LMIs by eigenvalues; then the claim itself, pointwise: for e on and inside
    E and the true dead-zone ψ (thresholds |α|(u_max ∓ τ_ref) at sampled t), the sector
    inequality ψ(ψ − Ge) ≤ 0 holds and V̇ = 2eᵀP((A_i + BK)e − Bψ) ≤ −rate·V at every vertex."""
    s = setup
    K, _, sec = certs
    P, G, T, rate = sec.P, sec.G, sec.T, sec.rate
    assert T > 0
    Acl = error_matrices(s["prism"]) + B_ERR @ K[None]
    scale = np.concatenate([1 / np.sqrt(np.diag(P)), [1 / np.sqrt(T)]])
    for A in Acl:
        M = np.block(
            [
                [A.T @ P + P @ A + rate * P, (-P @ B_ERR[:, 0] + G * T)[:, None]],
                [(-B_ERR[:, 0] @ P + T * G)[None], np.array([[-2 * T]])],
            ]
        )
        assert np.max(np.linalg.eigvalsh(M * np.outer(scale, scale))) < 0
    h = K - G
    assert h @ np.linalg.solve(P, h) <= s["sat"].w_limit ** 2
    # pointwise, with the model's true (asymmetric, time-varying) dead-zone
    rng = np.random.default_rng(2)
    u = rng.normal(size=(4000, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u *= rng.uniform(0, 1, size=(4000, 1)) ** 0.25
    u[:1000] /= np.linalg.norm(u[:1000], axis=1, keepdims=True)  # on the boundary
    e = np.linalg.solve(np.linalg.cholesky(P).T, u.T).T
    sat = s["sat"]
    saturating = 0
    for k in np.linspace(0, len(sat.t) - 1, 9).astype(int):
        a, tau = sat.alpha_ref[k], sat.tau_ref[k]
        tau_u = tau + (e @ K) / a
        psi = a * (tau_u - np.clip(tau_u, -U_MAX, U_MAX))  # w-units dead-zone of K e
        saturating += int(np.sum(psi != 0))
        assert np.all(psi * (psi - e @ G) <= 1e-9 * np.abs(e @ K) ** 2)
        v = np.einsum("bi,ij,bj->b", e, P, e)
        for A in Acl:
            vdot = 2 * np.einsum("bi,ij,bj->b", e, P, e @ A.T - psi[:, None] * B_ERR[:, 0])
            assert np.all(vdot <= -rate * v + 1e-9 * v)
    assert saturating > 0  # the sector ellipsoid does reach where the torque saturates


def test_sector_radius_at_least_linear_and_design_beats_nothing(setup, certs):
    """r(sector) ≥ r(linear) (the linear region is the sector case G = 0); the synthesis on the
    box is certified, and re-certifying its K finds at least its own radius."""
    s = setup
    _, lin, sec = certs
    assert sec.radius >= lin.radius * (1 - 1e-6)
    d = satcert.design(s["box"], s["J"], s["sat"], kind="sector").require()
    again = satcert.certify_sector(d.K, s["box"], s["J"], s["sat"]).require()
    assert again.radius >= d.radius * (1 - 1e-3)  # same optimum up to the solver accuracy
    chk = satcert.check(d.K, d.P, s["box"], s["J"], s["sat"], d.rate, d.radius, d.G, d.T)
    assert chk.certified and chk.inclusion <= 1 and chk.corners < 1


def test_plant_from_certified_corners(setup, certs):
    """The nonlinear saturated Acrobot from the four corners of h2-box's sector box: no flag,
    V non-increasing as certified, and success (‖x(T) − x_ref(T)‖∞ ≤ ‖x(0) − x_ref(0)‖∞)."""
    s = setup
    _, _, sec = certs
    pc = satcert.plant_check(DEFAULT_PARAMS, s["ref"], sec, n=4)
    np.testing.assert_allclose(np.abs(pc.delta), sec.radius, rtol=1e-15, atol=0)
    assert not pc.failed.any()
    assert pc.stayed.all() and pc.success.all() and pc.success_unsaturated.all()
    # the binding pair of corners lies on the boundary of E, the other pair inside
    assert np.all(pc.v0 <= 1.0) and np.max(pc.v0) >= 1.0 - 1e-8


def test_check_rejects_a_broken_certificate(setup, certs):
    """The numpy check is not a rubber stamp: a larger radius or a gain that saturates on E
    fails it."""
    s = setup
    K, lin, sec = certs
    args = (s["prism"], s["J"], s["sat"], lin.rate)
    assert satcert.check(K, lin.P, *args, lin.radius).certified
    assert not satcert.check(K, lin.P, *args, lin.radius * 1.01).certified
    assert not satcert.check(2 * K, lin.P, *args, lin.radius).certified
    assert not satcert.check(K, sec.P, *args, sec.radius, sec.G, sec.T * 1e-6).certified


def test_torque_sensitivity_against_finite_differences(setup):
    """c = ∂τ_pp/∂e (jax: grad and the Jacobian of T) against central differences of
    τ_pp(T⁻¹(ξ_ref + h e_j)) through the Newton inverse transform, at five nodes."""
    ref = setup["ref"]
    c = satcert.torque_sensitivity(ref, every=1024)
    nodes = range(0, ref.x.shape[0], 1024)
    assert c.shape == (len(nodes), 4)
    for n, k in enumerate(nodes):
        xi = coords.to_xi(DEFAULT_PARAMS, ref.x[k])

        def tau(xi_, k=k):
            x = coords.from_xi(DEFAULT_PARAMS, xi_, q2_guess=ref.x[k, 1])
            return float(R.pseudo_passive_torque(DEFAULT_PARAMS, x))

        for j in range(4):
            h = 1e-5 * max(1.0, abs(float(xi[j])))
            fd = (tau(xi.at[j].add(h)) - tau(xi.at[j].add(-h))) / (2 * h)
            np.testing.assert_allclose(c[n, j], fd, rtol=1e-5, atol=1e-7 * np.abs(c[n]).max())


def test_first_order_model_certificate(setup):
    """The first-order model: every inclusion row recomputed from α and τ_pp at its node, and
    the certificate's E lies in |(K + α_ref c(t) − G) e| ≤ |α_ref|(u_max − |τ_ref|) there."""
    s = setup
    ref = s["ref"]
    sat1 = satcert.saturation_model(ref, U_MAX, "first_order", every=256)
    K = np.array(GAINS["h2-box"])
    cert = satcert.certify_sector(K, s["prism"], s["J"], sat1).require()
    assert cert.model == "first_order"
    nodes = range(0, ref.x.shape[0], 256)
    c = satcert.torque_sensitivity(ref, every=256)
    for n, k in enumerate(nodes):
        a = float(coords.alpha(DEFAULT_PARAMS, ref.x[k]))
        tau = float(R.pseudo_passive_torque(DEFAULT_PARAMS, ref.x[k]))
        np.testing.assert_allclose(sat1.limits[n], abs(a) * (U_MAX - abs(tau)), rtol=1e-12)
        h = K + a * c[n] - cert.G
        assert h @ np.linalg.solve(cert.P, h) <= sat1.limits[n] ** 2
    with pytest.raises(InputError, match="model"):
        satcert.saturation_model(ref, U_MAX, "exact")


def test_projector_keeps_the_sector_region(setup, certs):
    """lmi.Projector with satcert.region_constraints: a target gain that loses the region is
    mapped to a gain that an independent certify_sector certifies for the whole box R."""
    from jaxacro import lmi

    s = setup
    K0, _, sec = certs
    R_box = 0.9 * sec.radius
    Q0 = np.linalg.inv(sec.P)
    extra = satcert.region_constraints(s["prism"], s["J"], s["sat"], R_box)
    pr = lmi.Projector(s["prism"], Q0, K0 @ Q0, extra=extra)
    target = K0 * np.array([1.2, 0.9, 1.1, 1.0])
    assert satcert.certify_sector(target, s["prism"], s["J"], s["sat"]).radius < R_box
    p = pr.project(target, force_sdp=True)
    assert p.distance > 0
    again = satcert.certify_sector(p.K, s["prism"], s["J"], s["sat"]).require()
    assert again.radius >= R_box
    with pytest.raises(InputError, match="region"):
        satcert.region_constraints(s["prism"], s["J"], s["sat"], -1.0)


def test_bad_input_is_one_line_input_error(setup):
    s = setup
    with pytest.raises(InputError, match="peak torque") as e1:
        satcert.saturation_model(s["ref"], 0.5)
    with pytest.raises(InputError, match="K must be") as e2:
        satcert.certify_linear(np.ones(3), s["prism"], s["J"], s["sat"])
    with pytest.raises(InputError, match="vertices") as e3:
        satcert.certify_sector(np.ones(4), np.ones((4, 2)), s["J"], s["sat"])
    with pytest.raises(InputError, match="rate") as e4:
        satcert.certify_sector(np.ones(4), s["prism"], s["J"], s["sat"], rate=-1)
    for e in (e1, e2, e3, e4):
        assert "\n" not in str(e.value)


@pytest.mark.parametrize("excess", [0.05, -0.05])
def test_check_refuses_an_ellipsoid_just_outside_its_regions(setup, certs, excess):
    """The two inclusions of the numpy check at their boundary, recomputed here by hand:
    E = {e: eᵀPe ≤ 1} lies in the linear region |K e| ≤ ū iff sqrt(K P⁻¹ Kᵀ)/ū ≤ 1, and the
    δ-box corners c (J c, radius r) lie in E iff r² (Jc)ᵀP(Jc) ≤ 1. Scaling P (the decay rates do
    not change) or r puts each at 1 ± 5%: accepted at 0.95, refused at 1.05."""
    s = setup
    K, lin, _ = certs
    sat, J = s["sat"], s["J"]
    args = (s["prism"], J, sat, lin.rate)
    h = K[None] + sat.offsets  # the inclusion rows (frozen model: one row, offset 0, limit ū)
    inc = np.max(np.sqrt(np.einsum("ki,ij,kj->k", h, np.linalg.inv(lin.P), h)) / sat.limits)
    corners = J @ np.array([[1.0, 1.0], [1.0, -1.0]]).T  # ±c give the same value
    cor = lin.radius**2 * np.max(np.einsum("ic,ij,jc->c", corners, lin.P, corners))
    assert inc <= 1 and cor <= 1 + 1e-12
    # inclusion at 1 + excess: P' = P (inc / (1 + excess))²; the radius shrunk to keep the corners
    scale = (inc / (1 + excess)) ** 2
    radius = lin.radius / np.sqrt(max(scale, 1.0)) * (1 - 1e-9)
    chk = satcert.check(K, lin.P * scale, *args, radius)
    np.testing.assert_allclose(chk.inclusion, 1 + excess, rtol=1e-9, atol=0)
    assert chk.corners <= 1 and chk.certified == (excess < 0)
    # the corners at 1 + excess (P unchanged)
    radius = lin.radius * np.sqrt((1 + excess) / cor)
    chk = satcert.check(K, lin.P, *args, radius)
    np.testing.assert_allclose(chk.corners, 1 + excess, rtol=1e-9, atol=0)
    assert chk.inclusion <= 1 and chk.certified == (excess < 0)
