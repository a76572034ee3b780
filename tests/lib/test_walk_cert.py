"""Walking certificates across the impact (jaxacro.walking.certify, docs/saturation.md §10),
re-checked with numpy, scipy and finite differences, independently of the SDPs that produced
them."""

import jax
import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sla

import jaxacro  # noqa: F401  (float64)
from jaxacro import coords, designs, errordyn, polytopes, satcert
from jaxacro.errors import InputError
from jaxacro.walking import certify
from jaxacro.walking import gait as G
from jaxacro.walking import poincare as Pc

U_MAX = 10.0
CORNERS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g, mu = gait_256, gait_mu  # solve_gait(n_steps=256), its 100 μ samples (tests/conftest.py)
    polys: dict = {}
    K = {n: np.asarray(designs.build(n, mu, polys).K) for n in ("box", "h2-box")}
    wm = certify.walking_model(g, U_MAX)
    sm = {n: certify.certify_step_map(g, k, wm) for n, k in K.items()}
    return {"g": g, "mu": mu, "K": K, "wm": wm, "sm": sm, "box": polys["box"].vertices}


def test_step_map_matrix_is_the_poincare_jacobian(setup):
    """M = Ξ Φ(T, 0) from the certificate code equals poincare.jacobian_linear and the
    finite-difference Jacobian of the hybrid return map; Φ(T/2, 0) equals scipy's solution."""
    g, wm, K = setup["g"], setup["wm"], setup["K"]["h2-box"]
    M = setup["sm"]["h2-box"].M
    np.testing.assert_allclose(M, Pc.jacobian_linear(g, K), rtol=1e-10, atol=1e-12)
    DT = np.asarray(Pc.xi_jacobian(g, g.x0))
    M_fd = DT @ Pc.jacobian_fd(g, K) @ np.linalg.inv(DT)
    np.testing.assert_allclose(M, M_fd, rtol=0, atol=2e-5 * np.max(np.abs(M)))
    # the transition matrix at mid-step against scipy (RK45 at tight tolerance)
    Phis = certify.step_transitions(g, K)
    n = g.n_step
    BK = errordyn.B_ERR @ K[None]

    mu_at = jax.jit(lambda t: errordyn.mu(g.walker, G.gait_state(g, t)))

    def rhs(t, y):
        A = errordyn.error_matrices(np.asarray(mu_at(t)))
        return ((A + BK) @ y.reshape(4, 4)).ravel()

    t_half = float(g.t[n // 2])
    sol = si.solve_ivp(rhs, (0.0, t_half), np.eye(4).ravel(), rtol=1e-10, atol=1e-12)
    ref = sol.y[:, -1].reshape(4, 4)
    np.testing.assert_allclose(Phis[n // 2], ref, rtol=0, atol=1e-6 * np.max(np.abs(ref)))
    np.testing.assert_allclose(wm.Xi @ Phis[-1], M, rtol=1e-12, atol=1e-14)


def test_torque_sensitivity_on_the_gait_against_finite_differences(setup):
    """c(t) = ∂τ/∂e with τ = (w_ref(t) − β)/α: central differences through x = T⁻¹(ξ_ref + e)."""
    g, wm = setup["g"], setup["wm"]
    for k in (g.n_step // 3, g.n_step):
        t = float(g.t[k])
        xi = np.asarray(g.xi[k])
        w_t = float(G.w_ref(g.w_coeffs, t))

        def tau(e, xi=xi, w_t=w_t, k=k):
            x = coords.from_xi(g.walker, xi + e, q2_guess=float(g.x[k, 1]))
            return float(G.reference_torque_of(g.walker, x, w_t))

        h = 1e-6 * np.maximum(1.0, np.abs(xi))
        fd = [(tau(h[j] * np.eye(4)[j]) - tau(-h[j] * np.eye(4)[j])) / (2 * h[j]) for j in range(4)]
        np.testing.assert_allclose(wm.c[k], fd, rtol=1e-5, atol=1e-7 * np.max(np.abs(fd)))
        assert abs(tau(np.zeros(4)) - float(g.tau[k])) < 1e-9


@pytest.mark.parametrize("name", ["box", "h2-box"])
def test_step_map_certificate_rechecked_with_numpy(setup, name):
    """P ≻ 0; the generalised eigenvalues of (MᵀPM, P) are ≤ λ² < 1; the torque rows
    (K + α_ref c) Φ(t_k, 0) stay within ū(t_k) on E at every node; the box corners lie in E
    and the radius is tight; V(Mⁿe0) ≤ λ²ⁿ for e0 on the boundary of E."""
    g, wm, K = setup["g"], setup["wm"], setup["K"][name]
    sm = setup["sm"][name]
    assert sm.certified, sm.message
    P, M, lam, r = sm.P, sm.M, sm.lam, sm.radius
    assert np.min(np.linalg.eigvalsh(P)) > 0
    ev = sla.eigh(M.T @ P @ M, P, eigvals_only=True)
    assert ev.max() <= lam**2 * (1 + 1e-9) and lam < 1
    assert sm.rho < lam
    Phis = certify.step_transitions(g, K)
    h = K[None] + wm.alpha[:, None] * wm.c  # (n+1, 4)
    v = np.einsum("ki,kij->kj", h, Phis)
    lim = np.abs(wm.alpha) * (U_MAX - np.abs(wm.tau))
    worst = np.sqrt(np.einsum("ki,ki->k", v, np.linalg.solve(P, v.T).T)) / lim
    assert worst.max() <= 1 + 1e-9
    q = np.array([(r * wm.J @ c) @ P @ (r * wm.J @ c) for c in CORNERS])
    assert q.max() <= 1 and q.max() > 1 - 1e-6  # inside, and the largest such box
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(P)
    for _ in range(8):
        u = rng.normal(size=4)
        e0 = np.linalg.solve(L.T, u / np.linalg.norm(u))  # e0ᵀPe0 = 1
        e = e0
        for n in range(1, 6):
            e = M @ e
            assert e @ P @ e <= lam ** (2 * n) * (1 + 1e-8)
    # and the reported numbers are the numpy check's
    chk = certify.check_step_map(P, M, certify.step_rows(K, Phis, wm), wm.J, lam, r)
    assert chk.certified and abs(chk.lam - np.sqrt(ev.max())) < 1e-9


def test_infeasible_step_map_is_reported_not_a_garbage_p(setup):
    """λ below ρ(M): no Q can exist; the certificate says so (no P, radius 0)."""
    g, wm, K = setup["g"], setup["wm"], setup["K"]["box"]
    rho = setup["sm"]["box"].rho
    bad = certify.certify_step_map(g, K, wm, lam=0.9 * rho)
    assert bad.status == "infeasible" and bad.P is None and bad.radius == 0.0
    assert not bad.certified and "ρ(M)" in bad.message
    # just above ρ(M) a certificate exists again (feasibility is decided by the spectrum)
    ok = certify.certify_step_map(g, K, wm, lam=min(0.99, 1.05 * rho))
    assert ok.certified and ok.radius > 0


def test_across_impact_infeasible_for_the_real_impact(setup):
    """The impact Ξ has |eigenvalue| 1, so λmax(ΞᵀPΞ, P) ≥ 1 for every P; the least V factor
    per step the certificate reports is at least that, and nothing is certified."""
    wm, K = setup["wm"], setup["K"]["box"]
    ai = certify.certify_across_impact(K, setup["box"], wm, rates=(0.0,))
    rho_xi = np.max(np.abs(np.linalg.eigvals(wm.Xi)))
    assert abs(rho_xi - 1) < 1e-9
    assert not ai.feasible and ai.status == "infeasible" and ai.P is None and ai.radius == 0
    assert ai.best_step_factor >= rho_xi**2 * (1 - 1e-9)
    assert ai.best_step_factor > 1 and "least V factor" in ai.message


def test_across_impact_feasible_for_a_contracting_impact(setup):
    """With the impact scaled down (0.2 Ξ) the ellipsoid exists; numpy re-checks the 5×5 sector
    LMIs at every vertex, the impact growth ≤ exp(rate·T), the inclusion, and the corners."""
    wm, K, V = setup["wm"], setup["K"]["box"], setup["box"]
    wm2 = wm._replace(Xi=0.2 * wm.Xi)
    ai = certify.certify_across_impact(K, V, wm2, rates=(0.0, 0.1))
    assert ai.feasible, ai.message
    P, c = ai.P, ai.certificate
    G_, T_ = c.G, c.T
    # impact: generalised eigenvalues
    ev = sla.eigh(wm2.Xi.T @ P @ wm2.Xi, P, eigvals_only=True)
    assert ev.max() <= np.exp(ai.rate * wm.T) * (1 + 1e-9)
    assert abs(ev.max() - ai.impact_growth) <= 1e-8 * ev.max()
    assert ai.step_factor < 1
    # sector LMIs in the unit-diagonal basis of P (a congruence)
    t = 1 / np.sqrt(np.diag(P))
    Pt = P * np.outer(t, t)
    for A in errordyn.error_matrices(V) + errordyn.B_ERR @ K[None]:
        At = A * (t[None, :] / t[:, None])
        z = t * (P @ errordyn.B_ERR[:, 0] - G_ * T_)
        top = At.T @ Pt + Pt @ At + ai.rate * Pt
        Mx = np.block([[top, -z[:, None]], [-z[None, :], np.array([[-2 * T_]])]])
        assert np.linalg.eigvalsh(Mx).max() < 0
    h = K - G_
    assert h @ np.linalg.solve(P, h) <= wm.sat.w_limit**2 * (1 + 1e-9)
    q = max((ai.radius * wm.J @ cc) @ P @ (ai.radius * wm.J @ cc) for cc in CORNERS)
    assert q <= 1
    # the impact constraint only restricts: not larger than the plain sector certificate
    plain = satcert.certify_sector(K, V, wm.J, wm.sat, ai.rate)
    assert ai.radius <= plain.radius * (1 + 1e-6)


def test_bad_walking_input_is_one_line_input_error(setup):
    g, wm, K = setup["g"], setup["wm"], setup["K"]["box"]
    with pytest.raises(InputError) as e1:
        certify.certify_step_map(g, K, wm, lam=1.5)
    with pytest.raises(InputError) as e2:
        certify.walking_model(g, 0.5)  # below the gait's peak |τ_ref| ≈ 1.26 Nm
    with pytest.raises(InputError) as e3:
        certify.walk_check(g, K, setup["sm"]["box"].P, 0.01, U_MAX, n=2)
    for e in (e1, e2, e3):
        assert "\n" not in str(e.value)
    assert polytopes.box(setup["mu"]).vertices.shape == (8, 3)


def test_scheduled_certificate_rechecked_with_numpy(setup):
    """E(t) with P piecewise linear: at the end points and at the midpoint of every segment (P and
    Ṗ interpolated; μ at dense samples of the segment, not only the box vertices) V̇ < 0; the
    torque row stays inside ū; ΞᵀP(0)Ξ ⪯ P(T) by generalised eigenvalues; the V factor per
    linearised step λmax(MᵀP(0)M, P(0)) < 1; the corners lie in E(0)."""
    g, wm, K = setup["g"], setup["wm"], setup["K"]["box"]
    c = certify.certify_scheduled(g, K, wm, segments=32)
    assert c.certified, c.message
    P, N = c.P, c.segments
    dt = wm.T / N
    _, mu = G.mu_samples(g, 4 * g.n_step + 1)
    per = 4 * g.n_step // N
    BK = errordyn.B_ERR @ K[None]
    for j in range(N):
        Pdot = (P[j + 1] - P[j]) / dt
        lim = np.min(wm.limits[j * (g.n_step // N) : (j + 1) * (g.n_step // N) + 1])
        for k in range(0, per + 1, per // 4):
            th = k / per
            Pk = (1 - th) * P[j] + th * P[j + 1]
            A = errordyn.error_matrices(mu[j * per + k][None])[0] + BK
            Mx = Pdot + A.T @ Pk + Pk @ A
            assert sla.eigh(Mx, Pk, eigvals_only=True).max() < 0
            assert K @ np.linalg.solve(Pk, K) <= lim**2 * (1 + 1e-9)  # |K e| ≤ ū on E(t)
    assert sla.eigh(wm.Xi.T @ P[0] @ wm.Xi, P[N], eigvals_only=True).max() <= 1 + 1e-9
    M = setup["sm"]["box"].M
    f = sla.eigh(M.T @ P[0] @ M, P[0], eigvals_only=True).max()
    assert f < 1 and abs(f - c.step_factor) <= 1e-8
    q = max((c.radius * wm.J @ cc) @ P[0] @ (c.radius * wm.J @ cc) for cc in CORNERS)
    assert 1 - 1e-6 < q <= 1
    with pytest.raises(InputError):
        certify.certify_scheduled(g, K, wm, segments=7)  # must divide the 256 steps


@pytest.mark.parametrize("excess", [0.05, -0.05])
def test_step_map_check_refuses_an_ellipsoid_just_outside_the_torque_region(setup, excess):
    """The step-map check's torque condition at its boundary, recomputed by hand: max over the
    step's nodes of sqrt(v_k P⁻¹ v_kᵀ) (v_k the rows of ``step_rows``, already divided by ū(t_k))
    ≤ 1. P scaled (λ does not change) to put it at 1 ± 5%: accepted at 0.95, refused at 1.05."""
    g, wm, K = setup["g"], setup["wm"], setup["K"]["h2-box"]
    sm = setup["sm"]["h2-box"]
    rows = certify.step_rows(K, certify.step_transitions(g, K), wm)
    tq = np.max(np.sqrt(np.einsum("ki,ij,kj->k", rows, np.linalg.inv(sm.P), rows)))
    assert tq <= 1
    scale = (tq / (1 + excess)) ** 2
    radius = sm.radius / np.sqrt(max(scale, 1.0)) * (1 - 1e-9)  # the corners stay inside
    chk = certify.check_step_map(sm.P * scale, sm.M, rows, wm.J, sm.lam, radius)
    np.testing.assert_allclose(chk.torque, 1 + excess, rtol=1e-9, atol=0)
    assert chk.corners <= 1 and chk.lam <= sm.lam and chk.certified == (excess < 0)


def test_scheduled_certificate_is_refused_when_its_recheck_finds_the_torque_region_exceeded(
    setup, monkeypatch
):
    """certify_scheduled certifies only what its numpy re-check (``check_scheduled``) confirms:
    with the re-check's inclusion reported 5% over (K P⁻¹ Kᵀ/ū² = 1.05; the SDP itself keeps it
    ≤ 1, so only a solver's inaccuracy could get there), the status is check_failed."""
    g, wm, K = setup["g"], setup["wm"], setup["K"]["box"]
    real = certify.check_scheduled
    seen = []

    def over(*args, **kw):
        decay, inc, imp, step, cor = real(*args, **kw)
        seen.append(inc)
        return decay, 1.05, imp, step, cor

    monkeypatch.setattr(certify, "check_scheduled", over)
    c = certify.certify_scheduled(g, K, wm, segments=32)
    assert seen and max(seen) <= 1  # the real re-check passed: only the inclusion is off
    assert not c.certified and c.inclusion == 1.05
