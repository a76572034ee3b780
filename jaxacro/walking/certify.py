"""Walking certificates: errors certified across the impact, on a periodic gait (docs/saturation.md
§10).

On a periodic gait of :mod:`jaxacro.walking.gait`, with e⁺ = Ξ e(T) across the impact
(:func:`impact_jacobian`) and the saturation model of :mod:`jaxacro.satcert` on the gait's step
(:func:`gait_track`, :func:`walking_model`):

- :func:`certify_across_impact`: one ellipsoid, in-step sector decay and Ξ Q Ξᵀ ⪯ exp(rate·T) Q,
  or the least V factor per step when none exists;
- :func:`certify_scheduled`: E(t) = {eᵀP(t)e ≤ 1}, P piecewise linear on the step's clock,
  ΞᵀP(0)Ξ ⪯ P(T);
- :func:`certify_step_map`: first order, M Q Mᵀ ⪯ λ²Q, M = Ξ Φ(T, 0), the torque unsaturated on
  Φ(t_k, 0)E;
- :func:`walk_check`: ``walking.walk_batch`` from inside a certified region, judged by
  ``walking.sweep.walks``.

Each is re-checked with numpy before it is called certified, as the one-step certificates of
:mod:`jaxacro.satcert` (whose building blocks it uses).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from .. import coords, integrators
from .. import validate as vd
from ..errordyn import B_ERR, error_matrices
from ..errordyn import mu as mu_of
from ..errors import InputError, Status, require_certified
from ..lmi import lyapunov_start, solve, whitened_max_eig
from ..satcert import (
    CORNERS,
    EPS_BOUND,
    EPS_LMI,
    KINDS,
    RADIUS_SHRINK,
    SDP,
    EllipsoidCertificate,
    SaturationModel,
    Track,
    box_radius,
    certify_ellipsoid,
    decay_rates,
    delta_section,
    delta_starts,
    impact_growth,
    initial_error_map,
    neg_def,
    outcome,
    saturation_model,
    start_scaling,
    strict_margin,
    torque_sensitivity,
    unit_diag,
)
from . import hybrid as wk
from . import poincare
from .gait import Gait, gait_state, mu_samples, step_index, w_ref
from .sweep import initial_states, walk_errors, walks

__all__ = [
    "STEP_LAMBDA",
    "gait_track",
    "impact_jacobian",
    "step_transitions",
    "step_scales",
    "segment_decay",
    "WalkingModel",
    "walking_model",
    "max_common_rate",
    "min_impact_growth",
    "AcrossImpact",
    "certify_across_impact",
    "StepMapCheck",
    "StepMapCertificate",
    "step_rows",
    "check_step_map",
    "certify_step_map",
    "WalkCheck",
    "walk_check",
    "ScheduledCertificate",
    "check_scheduled",
    "certify_scheduled",
]

STEP_LAMBDA = 0.9  # default contraction of √V per step that the step-map certificate states
GROWTH_RTOL = 0.02  # relative bracket of the bisection on the impact growth γ
GROWTH_MAX = 1e4  # the bisection on γ gives up above it ("at least GROWTH_MAX")


def gait_track(g: Gait) -> Track:
    """The step of gait g as the saturation model sees it (:class:`jaxacro.satcert.Track`): the
    nodes up to T, and w_ref the gait's polynomial there (docs/saturation.md §10)."""
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    n = step_index(g) + 1
    t = g.t[:n]
    return Track(params=g.walker, t=t, x=g.x[:n], tau=g.tau[:n], w=w_ref(g.w_coeffs, t))


def impact_jacobian(g: Gait) -> np.ndarray:
    """Ξ (4, 4): the error after the impact, e⁺ = Ξ e(T) to first order, in ξ-error coordinates
    (the impact Jacobian times the saltation factor, docs/walking.md §6). It is the return-map
    Jacobian M = Ξ Φ(T, 0) of ``poincare.jacobian_linear`` over an empty step (Φ = I)."""
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    return poincare.jacobian_linear(g, np.zeros(4), n_steps=0)


@jax.jit
def _transitions(g: Gait, K):
    n = step_index(g)
    h = g.T / n
    BK = jnp.asarray(B_ERR) @ K[None, :]

    def field(Phi, t):
        return (error_matrices(mu_of(g.walker, gait_state(g, t))) + BK) @ Phi

    step = integrators.rk4(field, h)

    def body(Phi, k):
        nxt = step(Phi, k * h)
        return nxt, nxt

    eye = jnp.eye(4, dtype=g.x0.dtype)
    _, Phis = jax.lax.scan(body, eye, jnp.arange(n, dtype=g.x0.dtype))
    return jnp.concatenate([eye[None], Phis])


def step_transitions(g: Gait, K) -> np.ndarray:
    """Φ(t_k, 0) at the step's nodes t_k = k T/n, k = 0 … n, shape (n+1, 4, 4): RK4 on
    dΦ/dt = (A(μ(t)) + BK) Φ on the gait's grid (the integration of ``poincare.jacobian_linear``,
    so that Ξ Φ(T, 0) is its M)."""
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    return np.asarray(_transitions(g, jnp.asarray(vd.gain(K), dtype=g.x0.dtype)))


def step_scales(M, lam: float) -> np.ndarray:
    """d (4,): the scales of the discrete Lyapunov function of M/λ (Q = Σ (M/λ)ⁱ(M/λ)ⁱᵀ,
    d = sqrt(diag Q); ones where it fails): the diagonal basis P̃ = DPD, D = diag(1/d) ≈
    diag(1/sqrt(diag P)), of the scheduled and the cycle certificates' solves."""
    try:
        q = np.diag(sla.solve_discrete_lyapunov(M / lam, np.eye(4)))
    except (ValueError, np.linalg.LinAlgError):
        return np.ones(4)
    return np.sqrt(q) if np.all(np.isfinite(q) & (q > 0)) else np.ones(4)


class WalkingModel(NamedTuple):
    """What the walking certificates need of a gait at a torque limit (docs/saturation.md §10).

    Fields: T [s]; J (4, 2), e(0) = J δ at the start of a step; Xi (4, 4), :func:`impact_jacobian`;
    t (n+1,) the step's nodes; alpha, tau (n+1,) α_ref and τ_ref there; c (n+1, 4) the
    first-order torque change c(t) = ∂τ/∂e (:func:`torque_sensitivity`); limits (n+1,)
    ū(t) = |α_ref|(u_max − |τ_ref|); u_max [Nm]; sat: the frozen :class:`SaturationModel`
    (ū = min_t ū(t)) of the in-step certificates.
    """

    T: float
    J: np.ndarray
    Xi: np.ndarray
    t: np.ndarray
    alpha: np.ndarray
    tau: np.ndarray
    c: np.ndarray
    limits: np.ndarray
    u_max: float
    sat: SaturationModel


def walking_model(g: Gait, u_max: float) -> WalkingModel:
    """The :class:`WalkingModel` of gait g at ±u_max (InputError if u_max ≤ max |τ_ref|)."""
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    tr = gait_track(g)
    sat = saturation_model(tr, u_max)
    c = torque_sensitivity(tr, every=1)
    limits = np.abs(sat.alpha_ref) * (sat.u_max - np.abs(sat.tau_ref))
    return WalkingModel(
        T=float(g.T),
        J=initial_error_map(tr),
        Xi=impact_jacobian(g),
        t=sat.t,
        alpha=sat.alpha_ref,
        tau=sat.tau_ref,
        c=c,
        limits=limits,
        u_max=sat.u_max,
        sat=sat,
    )


# --- (1) one ellipsoid, in-step decay and the impact ------------------------------------------


class _Gevp(NamedTuple):
    problem: cp.Problem
    par: dict
    Qt: cp.Variable


@functools.lru_cache(maxsize=8)
def _gevp_sdp(m: int, impact: bool) -> _Gevp:
    """Feasibility of Q̃ ⪰ I, Ã_iQ̃ + Q̃Ã_iᵀ + rate·Q̃ ⪯ −ε I (every vertex) and, with
    ``impact``, [[γQ̃, Ξ̃Q̃], [Q̃Ξ̃ᵀ, Q̃]] ⪰ 0, in the scaled basis Q = DQ̃D (DPP)."""
    par = {
        "At": cp.Parameter((4 * m, 4), name="At"),
        "rate": cp.Parameter(nonneg=True, name="rate"),
        "eps": cp.Parameter(nonneg=True, name="eps"),
    }
    Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
    cons = [Qt >> np.eye(4)]
    for i in range(m):
        C = par["At"][4 * i : 4 * i + 4, :] @ Qt
        cons.append(neg_def(C + C.T + par["rate"] * Qt, par["eps"]))
    if impact:
        par["Xi"] = cp.Parameter((4, 4), name="Xi")
        par["gamma"] = cp.Parameter(nonneg=True, name="gamma")
        XQ = par["Xi"] @ Qt
        cons.append(cp.bmat([[par["gamma"] * Qt, XQ], [XQ.T, Qt]]) >> 0)
    return _Gevp(cp.Problem(cp.Minimize(cp.trace(Qt)), cons), par, Qt)


def _gevp_feasible(Acl, d, rate, Xi=None, gamma=None, solver_opts=None):
    """P of a feasible point of :func:`_gevp_sdp`, or None."""
    Di, D = np.diag(1.0 / d), np.diag(d)
    sdp = _gevp_sdp(Acl.shape[0], Xi is not None)
    At = np.einsum("ij,njk,kl->nil", Di, Acl, D)
    sdp.par["At"].value = At.reshape(-1, 4)
    sdp.par["rate"].value = rate
    sdp.par["eps"].value = strict_margin(At)
    if Xi is not None:
        sdp.par["Xi"].value = Di @ Xi @ D
        sdp.par["gamma"].value = gamma
    status, _ = solve(sdp.problem, solver_opts)
    if not status.ok or sdp.Qt.value is None:
        return None
    try:
        P = Di @ np.linalg.inv(0.5 * (sdp.Qt.value + sdp.Qt.value.T)) @ Di
    except np.linalg.LinAlgError:
        return None
    P = 0.5 * (P + P.T)
    return P if np.all(np.isfinite(P)) else None


def max_common_rate(K, vertices, iters: int = 10, solver_opts=None) -> float:
    """The largest rate ρ (bisection, ``iters`` halvings) for which one P gives V̇ ≤ −ρV at every
    vertex of the unsaturated loop, re-checked with numpy; 0 if none decays (ρ ≤ 0)."""
    K, V = vd.gain(K), vd.mu_vertices(vertices)
    iters = vd.count("iters", iters)
    A_all = error_matrices(V)
    Acl = A_all + B_ERR @ K[None]
    hi = -2.0 * float(np.max(np.real(np.linalg.eigvals(Acl))))
    if not hi > 0:
        return 0.0
    d = start_scaling(A_all, K, 1.0, 0.0)
    lo = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        P = _gevp_feasible(Acl, d, mid, solver_opts=solver_opts)
        if P is not None and np.min(decay_rates(P, Acl)) > mid:
            lo = mid
        else:
            hi = mid
    return lo


def min_impact_growth(K, vertices, Xi, rate: float, solver_opts=None):
    """(γ*, P): the smallest impact growth λmax(ΞᵀPΞ, P) (:func:`impact_growth`) over the P
    whose V decays at ``rate`` at every vertex of the unsaturated loop — a generalised
    eigenvalue problem, by bisection on γ to GROWTH_RTOL; γ* and P are the best feasible
    point found, re-checked with numpy (γ* = impact_growth(P)); (inf, None) if none below
    GROWTH_MAX or no P decays at ``rate``."""
    K, V = vd.gain(K), vd.mu_vertices(vertices)
    Xi = np.asarray(vd.matrix("Xi", Xi, 4))
    rate = vd.decay_rate(rate)
    A_all = error_matrices(V)
    Acl = A_all + B_ERR @ K[None]
    d = start_scaling(A_all, K, 1.0, rate)
    lo = max(float(np.max(np.abs(np.linalg.eigvals(Xi)))) ** 2, 1e-12)  # γ ≥ ρ(Ξ)²
    hi, best = GROWTH_MAX, None
    P = _gevp_feasible(Acl, d, rate, Xi, hi, solver_opts)
    if P is None or not np.min(decay_rates(P, Acl)) > rate:
        return np.inf, None
    best = (impact_growth(P, Xi), P)
    hi = min(hi, best[0])
    while hi > lo * (1 + GROWTH_RTOL):
        mid = np.sqrt(lo * hi)
        P = _gevp_feasible(Acl, d, rate, Xi, mid, solver_opts)
        if P is not None and np.min(decay_rates(P, Acl)) > rate:
            g_ = impact_growth(P, Xi)
            if g_ < best[0]:
                best = (g_, P)
            hi = min(mid, g_)
        else:
            lo = mid
    return best


class AcrossImpact(NamedTuple):
    """An ellipsoid certified across the impact (docs/saturation.md §10, (1)), or why none is.

    Fields:
      status: "certified" or "infeasible"; feasible: status == "certified".
      kind: the in-step certificate ("sector" or "linear", :func:`certify_sector`).
      P (4, 4) or None; rate [1/s]; radius (δ-box, 0 unless certified); P_delta (2, 2) or None.
      impact_growth: λmax(ΞᵀPΞ, P) of the certified P (else of the best P found).
      step_factor: impact_growth·exp(−rate·T), V's factor over one step and impact (< 1).
      best_step_factor, best_rate: min over the rates tried of γ*(rate)·exp(−rate·T)
        (:func:`min_impact_growth`, unsaturated loop: a lower bound for any in-step
        certificate of that rate) and where it is attained.
      max_rate: :func:`max_common_rate` (nan if not computed); rates: the rates tried.
      certificate: the in-step :class:`EllipsoidCertificate` (with the impact constraint) or None.
      message: why nothing is certified.
    """

    status: Status
    feasible: bool
    kind: str
    P: np.ndarray | None
    rate: float
    radius: float
    P_delta: np.ndarray | None
    impact_growth: float
    step_factor: float
    best_step_factor: float
    best_rate: float
    max_rate: float
    rates: tuple
    certificate: EllipsoidCertificate | None
    message: str

    @property
    def certified(self) -> bool:
        return self.feasible

    def require(self) -> AcrossImpact:
        """Self if certified, else raise the status's error with the message."""
        return require_certified(self, "across-impact certificate")


def certify_across_impact(
    K,
    vertices,
    wm: WalkingModel,
    kind: str = "sector",
    rates=None,
    samples=None,
    solver_opts: dict | None = None,
) -> AcrossImpact:
    """One ellipsoid E = {eᵀPe ≤ 1} at the start of a step that the in-step certificate of
    ``kind`` shrinks to {V ≤ exp(−rate·T)} by t = T and the impact maps back into E:

        in-step LMIs of :func:`certify_sector` at ``rate``,   Ξ Q Ξᵀ ⪯ exp(rate·T) Q,

    maximising the δ-box radius (docs/saturation.md §10, (1)). For each rate tried, first the
    least impact growth γ*(rate) of the unsaturated loop (:func:`min_impact_growth`); only where
    γ*(rate)·exp(−rate·T) < 1 is the radius SDP solved. Default rates: max_common_rate ×
    (0, 0.25, 0.5, 0.75, 0.95).

    Returns:
      :class:`AcrossImpact` (status "certified" only after the numpy checks).
    """
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
    K, V = vd.gain(K), vd.mu_vertices(vertices)
    r_max = float("nan")
    if rates is None:
        r_max = max_common_rate(K, V, solver_opts=solver_opts)
        rates = tuple(r_max * f for f in (0.0, 0.25, 0.5, 0.75, 0.95))
    rates = tuple(vd.decay_rate(r) for r in rates)
    best = (np.inf, float("nan"), None)  # (factor, rate, P)
    feasible_rates = []
    for r in rates:
        gam, P = min_impact_growth(K, V, wm.Xi, r, solver_opts)
        fac = gam * np.exp(-r * wm.T)
        if fac < best[0]:
            best = (fac, r, P)
        if fac < 1:
            feasible_rates.append(r)
    cert = None
    for r in feasible_rates:
        c = certify_ellipsoid(
            kind, K, V, wm.J, wm.sat, r, samples, 3, solver_opts, impact=(wm.Xi, np.exp(r * wm.T))
        )
        if c.certified and (cert is None or c.radius > cert.radius):
            cert = c
    if cert is None:
        growth = impact_growth(best[2], wm.Xi) if best[2] is not None else float("inf")
        msg = (
            f"no P makes V decay in the step and the impact map E into E: the least V factor per "
            f"step is {best[0]:.4g} (rate {best[1]:.3g}/s, impact growth {growth:.4g})"
            if not feasible_rates
            else "the in-step certificate with the impact constraint was not certified"
        )
        return AcrossImpact(
            status=Status.INFEASIBLE,
            feasible=False,
            kind=kind,
            P=None,
            rate=float(best[1]),
            radius=0.0,
            P_delta=None,
            impact_growth=growth,
            step_factor=float(best[0]),
            best_step_factor=float(best[0]),
            best_rate=float(best[1]),
            max_rate=r_max,
            rates=rates,
            certificate=None,
            message=msg,
        )
    growth = impact_growth(cert.P, wm.Xi)
    return AcrossImpact(
        status=Status.CERTIFIED,
        feasible=True,
        kind=kind,
        P=cert.P,
        rate=cert.rate,
        radius=cert.radius,
        P_delta=cert.P_delta,
        impact_growth=growth,
        step_factor=growth * float(np.exp(-cert.rate * wm.T)),
        best_step_factor=float(best[0]),
        best_rate=float(best[1]),
        max_rate=r_max,
        rates=rates,
        certificate=cert,
        message="",
    )


# --- (2) the step map, first order ----------------------------------------------------------


class StepMapCheck(NamedTuple):
    """The numpy re-check of a step-map certificate (no solver).

    Fields: certified (all below hold); p_min: λmin of P in its unit-diagonal basis (> 0);
    lam: √λmax(MᵀPM, P), the achieved contraction of √V per step (≤ the stated λ < 1);
    torque: max over every node t_k of the step of max_E |v_k e| / ū(t_k) (≤ 1), v_k =
    (K + α_ref c(t_k)) Φ(t_k, 0); corners: r² max_c (Jc)ᵀP(Jc) (≤ 1).
    """

    certified: bool
    p_min: float
    lam: float
    torque: float
    corners: float

    @classmethod
    def failed(cls, p_min: float) -> StepMapCheck:
        """The check of a P that is no metric (non-finite or p_min ≤ 0): every measure +inf."""
        inf = np.inf
        return cls(certified=False, p_min=p_min, lam=inf, torque=inf, corners=inf)


class StepMapCertificate(NamedTuple):
    """A first-order certificate of the step map (docs/saturation.md §10, (2)).

    Fields: status ("certified", "infeasible", "solver_error", "check_failed"); P (4, 4) or None;
    lam: the stated contraction of √V per step; radius: the δ-box radius (0 unless certified);
    M (4, 4) = Ξ Φ(T, 0); rho: its spectral radius; P_delta (2, 2) or None; check:
    :class:`StepMapCheck` or None; n_rows: torque rows in the SDP; solve_s; message.
    """

    status: Status
    P: np.ndarray | None
    lam: float
    radius: float
    M: np.ndarray
    rho: float
    P_delta: np.ndarray | None
    check: StepMapCheck | None
    n_rows: int
    solve_s: float
    message: str

    @classmethod
    def failed(cls, status: Status, *, lam, M, rho, n_rows, solve_s, message) -> StepMapCertificate:
        """The certificate of a step map that none was found for: no P, radius 0."""
        return cls(status=status, P=None, lam=lam, radius=0.0, M=M, rho=rho, P_delta=None,
                   check=None, n_rows=n_rows, solve_s=solve_s, message=message)  # fmt: skip

    @property
    def certified(self) -> bool:
        return self.status is Status.CERTIFIED

    def require(self) -> StepMapCertificate:
        """Self if certified, else raise the status's error with the message."""
        return require_certified(self, "step-map certificate")


def step_rows(K, Phis, wm: WalkingModel) -> np.ndarray:
    """v_k = (K + α_ref(t_k) c(t_k)) Φ(t_k, 0) / ū(t_k), shape (n+1, 4): the torque stays
    unsaturated at t_k, to first order, iff |v_k e(0)| ≤ 1."""
    vd.instance("wm", wm, WalkingModel, "a WalkingModel (see walking_model)")
    Phis = np.asarray(vd.array("Phis", Phis))
    if Phis.ndim != 3 or Phis.shape[1:] != (4, 4) or Phis.shape[0] != wm.c.shape[0]:
        raise InputError(f"Phis must have shape ({wm.c.shape[0]}, 4, 4), got {vd.show(Phis)}")
    h = vd.gain(K)[None] + wm.alpha[:, None] * wm.c
    return np.einsum("ki,kij->kj", h, Phis) / wm.limits[:, None]


def check_step_map(P, M, rows, J, lam: float, radius: float) -> StepMapCheck:
    """Re-check a step-map certificate with numpy: P ≻ 0, √λmax(MᵀPM, P) ≤ lam < 1,
    rows_k P⁻¹ rows_kᵀ ≤ 1 at every node (rows from :func:`step_rows`), r²(Jc)ᵀP(Jc) ≤ 1."""
    P = np.asarray(vd.matrix("P", P, 4, finite=False))
    M, J = np.asarray(vd.matrix("M", M, 4)), vd.error_map(J)
    rows = np.asarray(vd.batch("rows", rows, 4))
    lam = vd.number("lam", lam, lo=0.0, hi=1.0, open_lo=True, open_hi=True)
    radius = vd.number("radius", radius, nonneg=True)
    if not np.all(np.isfinite(P)):
        return StepMapCheck.failed(-np.inf)
    P = 0.5 * (P + P.T)
    t, Pt = unit_diag(P)
    p_min = float(np.min(np.linalg.eigvalsh(Pt))) if np.all(np.diag(P) > 0) else -np.inf
    if not p_min > 0:
        return StepMapCheck.failed(p_min)
    lam_a = float(np.sqrt(max(impact_growth(P, M), 0.0)))
    Lp = np.linalg.cholesky(Pt)
    tq = float(np.max(np.linalg.norm(np.linalg.solve(Lp, (np.asarray(rows) * t).T), axis=0)))
    cor = float(radius) ** 2 * float(
        np.max(np.einsum("ci,ij,cj->c", CORNERS, J.T @ P @ J, CORNERS))
    )
    ok = lam_a <= lam < 1 and tq <= 1.0 and cor <= 1.0 and radius >= 0
    return StepMapCheck(certified=bool(ok), p_min=p_min, lam=lam_a, torque=tq, corners=cor)


@functools.lru_cache(maxsize=8)
def _step_sdp(nk: int) -> SDP:
    """max r s.t. Q̃ ⪰ εI, [[λ²Q̃, M̃Q̃], [Q̃M̃ᵀ, Q̃]] ⪰ 0, ṽ_kQ̃ṽ_kᵀ ≤ 1 − ε' (as L vec Q̃, L_k =
    ṽ_k ⊗ ṽ_k), the corner LMIs; scaled basis Q = DQ̃D, M̃ = D⁻¹MD, ṽ_k = v_kD (DPP)."""
    par = {
        "Mt": cp.Parameter((4, 4), name="Mt"),
        "lam2": cp.Parameter(nonneg=True, name="lam2"),
        "L": cp.Parameter((nk, 16), name="L"),
        "v": cp.Parameter((4, 2), name="v"),
    }
    Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
    r = cp.Variable(name="r")
    MQ = par["Mt"] @ Qt
    one = np.array([[1.0 - EPS_BOUND]])
    cons = [
        Qt >> EPS_LMI * np.eye(4),
        cp.bmat([[par["lam2"] * Qt, MQ], [MQ.T, Qt]]) >> 0,
        par["L"] @ cp.reshape(Qt, (16,), order="C") <= 1.0 - EPS_BOUND,
    ]
    for j in range(2):
        v = cp.reshape(par["v"][:, j], (4, 1), order="C")
        cons.append(cp.bmat([[one, r * v.T], [r * v, Qt]]) >> 0)
    return SDP(cp.Problem(cp.Maximize(r), cons), par, {"Qt": Qt, "r": r})


def certify_step_map(
    g: Gait,
    K,
    wm: WalkingModel,
    lam: float = STEP_LAMBDA,
    every: int = 1,
    max_passes: int = 3,
    solver_opts: dict | None = None,
) -> StepMapCertificate:
    """The largest δ-box whose errors converge to the gait, step by step, without saturating —
    to first order in e (docs/saturation.md §10, (2)):

        maximise r  s.t.  Q ≻ 0,  M Q Mᵀ ⪯ λ² Q  (M = Ξ Φ(T, 0)),
                          v_k Q v_kᵀ ≤ 1 at every ``every``-th node t_k (:func:`step_rows`),
                          [[1, r cᵀJᵀ], [r Jc, Q]] ⪰ 0 at the δ-box corners;   P = Q⁻¹.

    Then e₀ ∈ E gives e_n = Mⁿe₀ ∈ λⁿE, and the torque stays below ±u_max at the nodes of every
    step. :func:`check_step_map` re-checks at every node; if only the nodes left out of the SDP
    fail, E is shrunk to pass (P scaled by the worst ratio²).

    Args:
      g: the gait; K: gain (4,); wm: :func:`walking_model`; lam: the stated λ, 0 < λ < 1
        (infeasible if λ < ρ(M)); every: node stride of the torque rows in the SDP.
    Returns:
      :class:`StepMapCertificate`.
    """
    t0 = time.perf_counter()
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    vd.instance("wm", wm, WalkingModel, "a WalkingModel (see walking_model)")
    K = vd.gain(K)
    lam = vd.number("the step contraction λ", lam, lo=0.0, hi=1.0, open_lo=True, open_hi=True)
    every, max_passes = vd.count("every", every), vd.count("max_passes", max_passes)
    Phis = step_transitions(g, K)
    M = wm.Xi @ Phis[-1]
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    rows = step_rows(K, Phis, wm)
    sub = rows[::every]
    if not rho < lam:  # an eigenvector w of Mᵀ gives |z|² w*Qw ≤ λ² w*Qw: no Q can exist
        msg = f"λ = {lam:g} is not above ρ(M) = {rho:.6g}: no Q ≻ 0 has MQMᵀ ⪯ λ²Q"
        dt = time.perf_counter() - t0
        return StepMapCertificate.failed(
            Status.INFEASIBLE, lam=lam, M=M, rho=rho, n_rows=sub.shape[0], solve_s=dt, message=msg
        )
    sdp = _step_sdp(sub.shape[0])
    Q0 = lyapunov_start(sla.solve_discrete_lyapunov, M / lam, np.eye(4))
    Q0 = np.eye(4) if Q0 is None else Q0
    s0 = float(np.max(np.einsum("ki,ij,kj->k", rows, Q0, rows)))
    d = np.sqrt(np.diag(Q0) / s0)
    best, status, msg, n = None, Status.SOLVER_ERROR, "", 0
    for n in range(1, max_passes + 1):
        Di, D = np.diag(1.0 / d), np.diag(d)
        vt = sub * d[None]
        p = sdp.par
        p["Mt"].value = Di @ M @ D
        p["lam2"].value = lam**2 * (1.0 - EPS_BOUND)
        p["L"].value = np.einsum("ki,kj->kij", vt, vt).reshape(-1, 16)
        p["v"].value = Di @ (wm.J @ CORNERS.T)
        status, msg = solve(sdp.problem, solver_opts)
        Qv = sdp.var["Qt"].value
        if not status.ok or Qv is None:
            break
        Qs = 0.5 * (Qv + Qv.T)
        try:
            P = Di @ np.linalg.inv(Qs) @ Di
        except np.linalg.LinAlgError:
            status, msg = Status.SOLVER_ERROR, "singular Q"
            break
        P = 0.5 * (P + P.T)
        if not np.all(np.isfinite(P)) or not np.all(np.diag(P) > 0):
            status, msg = Status.SOLVER_ERROR, "non-finite or indefinite P"
            break
        chk = check_step_map(P, M, rows, wm.J, lam, 0.0)
        if chk.lam <= lam and np.isfinite(chk.torque) and chk.torque > 1.0:
            P = P * chk.torque**2  # the nodes between the SDP's rows: shrink E to pass
        radius = (1.0 - RADIUS_SHRINK) * box_radius(P, wm.J)
        chk = check_step_map(P, M, rows, wm.J, lam, radius)
        if chk.certified and (best is None or radius > best[1]):
            best = (P, radius, chk)
        elif not chk.certified and best is None:
            msg = (
                f"numpy re-check failed (λ {chk.lam:.6g} vs {lam:g}, torque {chk.torque:.6f}, "
                f"corners {chk.corners:.6f})"
            )
        if np.all(np.diag(Qs) > 0):
            d = d * np.sqrt(np.diag(Qs))
    elapsed = time.perf_counter() - t0
    if best is None:
        st = outcome(status)
        if st is Status.INFEASIBLE:
            msg = (
                f"no Q has M Q Mᵀ ⪯ λ²Q with the torque rows (λ = {lam:g}, ρ(M) = {rho:.4g}) {msg}"
            )
        return StepMapCertificate.failed(
            st, lam=lam, M=M, rho=rho, n_rows=sub.shape[0], solve_s=elapsed, message=msg
        )
    P, radius, chk = best
    return StepMapCertificate(
        status=Status.CERTIFIED,
        P=P,
        lam=lam,
        radius=float(radius),
        M=M,
        rho=rho,
        P_delta=delta_section(P, wm.J),
        check=chk,
        n_rows=sub.shape[0],
        solve_s=elapsed,
        message="",
    )


# --- the honesty check on the walker ----------------------------------------------------------


class WalkCheck(NamedTuple):
    """Walks of the saturated walker from errors inside a certified region (arrays (n,)).

    Fields: n, success_rate (walks: every step completed, no flag, and ‖x⁺_N − x_ref(0)‖₂ ≤
    WALK_TOL·‖x⁺_0 − x_ref(0)‖₂); steps; delta (n, 2); success; flagged (any walking flag);
    steps_survived; error_ratio (‖x⁺_N − x_ref(0)‖₂ / ‖x⁺_0 − x_ref(0)‖₂); saturated (the torque
    reached ±u_max on some step); v_max: max over the post-impact errors e_n of V(e_n) (≤ 1:
    stayed in E); contraction: max_n (V(e_n)/V(e_0))^{1/2n}, the observed √V factor per step;
    reasons: counts of why walks fail ("flag: NAME" or "slow").
    """

    n: int
    success_rate: float
    steps: int
    delta: np.ndarray
    success: np.ndarray
    flagged: np.ndarray
    steps_survived: np.ndarray
    error_ratio: np.ndarray
    saturated: np.ndarray
    v_max: np.ndarray
    contraction: np.ndarray
    reasons: dict


@jax.jit
def _xi_errors(w, xs, x0):
    return jax.vmap(lambda x: coords.to_xi(w, x))(xs) - coords.to_xi(w, x0)[None, :]


def walk_check(
    g: Gait,
    K,
    P,
    radius: float,
    u_max: float,
    n: int = 32,
    seed: int = 0,
    steps: int = 20,
    n_per_step: int = 128,
    boundary_fraction: float = 0.25,
    step_min: float | None = None,
) -> WalkCheck:
    """Walk the saturated walker (``walking.walk_batch``, ±u_max, RK4 with n_per_step steps per
    T, the guard of docs/walking.md §3 with step_min [m], None: the gait's default) for
    ``steps`` steps from x0 = (q_ref(0), dq_ref(0)·(1 + δ)): the four corners of the
    certified δ-box, then n − 4 points of E's δ-section (:func:`sample_ellipse`, a quarter on
    its boundary); docs/saturation.md §10.

    Returns:
      :class:`WalkCheck`.
    """
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    n = vd.count("n (initial errors: the 4 box corners and more)", n, lo=4)
    seed, steps = vd.count("seed", seed, lo=0), vd.count("steps", steps)
    n_per_step = vd.count("n_per_step", n_per_step)
    boundary_fraction = vd.number("boundary_fraction", boundary_fraction, lo=0.0, hi=1.0)
    radius = vd.region_radius(radius)
    u_max = vd.number("u_max", u_max, positive=True)
    K = vd.gain(K)
    P = vd.pd_matrix("P", P)
    J = initial_error_map(gait_track(g))
    delta = delta_starts(delta_section(P, J), radius, n, seed, boundary_fraction)
    x0s = initial_states(g, delta)
    cfg = wk.WalkConfig(n_per_step=int(n_per_step), max_steps=int(steps), step_min=step_min)
    res = wk.walk_batch(g, jnp.asarray(K), jnp.asarray(x0s), float(u_max), cfg)
    xp = np.asarray(res.x_plus)  # (n, N+1, 4)
    err = walk_errors(g, xp)
    flags = np.stack([np.asarray(f) for f in res.flags], axis=1)  # (n, 5)
    flagged = np.any(flags >= 0, axis=1)
    survived = np.asarray(res.steps_survived)
    ratio = err[:, -1] / err[:, 0]
    success = walks(survived, err, steps)  # completed steps carry no flag
    e = np.asarray(_xi_errors(g.walker, jnp.asarray(xp.reshape(-1, 4)), g.x0)).reshape(xp.shape)
    V = np.einsum("bni,ij,bnj->bn", e, P, e)
    k = np.arange(1, steps + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        contraction = np.max((V[:, 1:] / V[:, :1]) ** (0.5 / k), axis=1)
    saturated = np.max(np.asarray(res.peak_tau), axis=1) >= u_max * (1 - 1e-12)
    reasons: dict = {}
    for i in np.flatnonzero(~success):
        if flagged[i]:
            name = wk.Flags._fields[int(np.argmax(np.where(flags[i] >= 0, -flags[i], -np.inf)))]
            key = f"flag: {name}"
        else:
            key = "slow"
        reasons[key] = reasons.get(key, 0) + 1
    return WalkCheck(
        n=int(delta.shape[0]),
        success_rate=float(np.mean(success)),
        steps=int(steps),
        delta=delta,
        success=success,
        flagged=flagged,
        steps_survived=survived,
        error_ratio=ratio,
        saturated=saturated,
        v_max=np.max(V, axis=1),
        contraction=contraction,
        reasons=reasons,
    )


# --- (1′) a clock-scheduled ellipsoid across the impact ---------------------------------------


class ScheduledCertificate(NamedTuple):
    """E(t) = {eᵀP(t)e ≤ 1}, P piecewise linear in the step's clock, certified across the impact
    (docs/saturation.md §10, (1′)).

    Fields: status ("certified", "infeasible", "solver_error", "check_failed"); P (N+1, 4, 4)
    at the segment ends t_j = jT/N, or None; radius (δ-box in E(0)); P_delta (2, 2) of E(0) or
    None; step_factor: λmax(MᵀP(0)M, P(0)), V(0)'s factor over one linearised step (< 1);
    decay: max over segments, vertices and ends of the scaled decay LMI's largest eigenvalue
    (< 0); inclusion: max_j max over the ends of K P⁻¹ Kᵀ / ū_j² (≤ 1); impact:
    λmax(ΞᵀP(0)Ξ, P(T)) (≤ 1); segments; solve_s; message.
    """

    status: Status
    P: np.ndarray | None
    radius: float
    P_delta: np.ndarray | None
    step_factor: float
    decay: float
    inclusion: float
    impact: float
    segments: int
    solve_s: float
    message: str

    @classmethod
    def failed(
        cls, status: Status, *, segments: int, solve_s: float, message: str
    ) -> ScheduledCertificate:
        """The certificate of a solve that gave no P (or none ≻ 0): radius 0, measures NaN."""
        nan = np.nan
        return cls(status=status, P=None, radius=0.0, P_delta=None, step_factor=nan, decay=nan,
                   inclusion=nan, impact=nan, segments=segments, solve_s=solve_s,
                   message=message)  # fmt: skip

    @property
    def certified(self) -> bool:
        return self.status is Status.CERTIFIED

    def require(self) -> ScheduledCertificate:
        """Self if certified, else raise the status's error with the message."""
        return require_certified(self, "scheduled walking certificate")


def _segment_data(g: Gait, K, wm: WalkingModel, segments: int, dense: int = 4):
    """Per segment j of [jT/N, (j+1)T/N]: the closed-loop matrices at the 8 vertices of the box of
    μ(t) over it (from ``dense``× the gait's nodes, both ends included), (N, 8, 4, 4), and the
    least threshold ū over its nodes, (N,)."""
    n = step_index(g)
    if not (isinstance(segments, (int, np.integer)) and segments >= 1 and n % segments == 0):
        raise InputError(f"segments must divide the gait's {n} steps, got {segments!r}")
    _, mu = mu_samples(g, dense * n + 1)
    per = dense * n // segments
    Acl, ub = [], []
    for j in range(segments):
        seg = mu[j * per : (j + 1) * per + 1]
        lo, hi = seg.min(axis=0), seg.max(axis=0)
        V = np.array(
            [[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])]
        )
        Acl.append(error_matrices(V) + B_ERR @ K[None])
        k = n // segments
        ub.append(float(np.min(wm.limits[j * k : (j + 1) * k + 1])))
    return np.stack(Acl), np.array(ub)


def check_scheduled(P, Acl, ub, K, M, Xi, J, T: float, radius: float, d) -> tuple:
    """Numpy re-check of :class:`ScheduledCertificate` conditions, in the diagonal basis d
    (P̃ = D P D, a congruence): (decay, inclusion, impact, step_factor, corners) — see its
    fields; corners = r² max_c (Jc)ᵀP(0)(Jc)."""
    N = P.shape[0] - 1
    D = np.diag(d)
    Pt = np.einsum("ij,njk,kl->nil", D, P, D)
    decay = -np.inf
    for j in range(N):
        Pdot = (Pt[j + 1] - Pt[j]) / (T / N)
        At = np.einsum("ij,njk,kl->nil", np.diag(1 / d), Acl[j], D)
        for Pe in (Pt[j], Pt[j + 1]):
            Mx = Pdot + np.swapaxes(At, -1, -2) @ Pe + Pe @ At
            decay = max(
                decay, float(np.max(np.linalg.eigvalsh(0.5 * (Mx + np.swapaxes(Mx, -1, -2)))))
            )
    kd = K * d
    inc = max(
        float(kd @ np.linalg.solve(Pt[j + e], kd)) / ub[j] ** 2 for j in range(N) for e in (0, 1)
    )
    Xt = np.diag(1 / d) @ Xi @ D
    impact = float(whitened_max_eig(Xt.T @ Pt[0] @ Xt, Pt[N]))
    step = impact_growth(P[0], M)
    cor = float(radius) ** 2 * float(
        np.max(np.einsum("ci,ij,cj->c", CORNERS, J.T @ P[0] @ J, CORNERS))
    )
    return decay, inc, impact, step, cor


def segment_decay(par: dict, Ps: list, j: int, Pe) -> list:
    """The decay LMIs of segment j at its end Pe (P_j or P_{j+1}) for the segment's 8 vertex
    matrices Ãᵢ (rows 4(8j+i) … of ``par["At"]``): Ṗ + ÃᵢᵀPe + PeÃᵢ ⪯ −eps·I, Ṗ = (P_{j+1} −
    P_j)·inv_dt (P piecewise linear in the clock; the scheduled and the cycle certificates)."""
    Pdot = par["inv_dt"] * (Ps[j + 1] - Ps[j])
    rows = (par["At"][4 * (8 * j + i) : 4 * (8 * j + i) + 4, :] for i in range(8))
    return [neg_def(Pdot + Ai.T @ Pe + Pe @ Ai, par["eps"]) for Ai in rows]


@functools.lru_cache(maxsize=4)
def _scheduled_sdp(N: int) -> SDP:
    """The SDP of :func:`certify_scheduled` for N segments in the scaled basis P̃ = DPD (DPP:
    At (N·8·4, 4) the scaled closed-loop vertex matrices, inv_dt = N/T, ub2 (N,) = ū_j², kd = KD,
    Xt = D⁻¹ΞD, L (2, 16) the corner rows ṽ ⊗ ṽ, eps the decay margin)."""
    par = {
        "At": cp.Parameter((N * 8 * 4, 4), name="At"),
        "inv_dt": cp.Parameter(nonneg=True, name="inv_dt"),
        "ub2": cp.Parameter(N, nonneg=True, name="ub2"),
        "kd": cp.Parameter((1, 4), name="kd"),
        "Xt": cp.Parameter((4, 4), name="Xt"),
        "L": cp.Parameter((2, 16), name="L"),
        "eps": cp.Parameter(nonneg=True, name="eps"),
    }
    Ps = [cp.Variable((4, 4), symmetric=True, name=f"P{j}") for j in range(N + 1)]
    s = cp.Variable(name="s")
    cons = [P >> EPS_LMI * np.eye(4) for P in Ps]
    kd = par["kd"]
    for j in range(N):
        for Pe in (Ps[j], Ps[j + 1]):
            cons += segment_decay(par, Ps, j, Pe)
            corner = cp.reshape(par["ub2"][j], (1, 1), order="C")
            cons.append(cp.bmat([[Pe, kd.T], [kd, corner]]) >> 0)
    XP = Ps[0] @ par["Xt"]
    # ΞᵀP_0Ξ ⪯ (1 − ε')P_N (Schur, P_0 ≻ 0)
    cons.append(cp.bmat([[(1.0 - EPS_BOUND) * Ps[N], XP.T], [XP, Ps[0]]]) >> 0)
    cons.append(par["L"] @ cp.reshape(Ps[0], (16,), order="C") <= s)
    return SDP(cp.Problem(cp.Minimize(s), cons), par, {"P": Ps, "s": s})


def certify_scheduled(
    g: Gait, K, wm: WalkingModel, segments: int = 32, solver_opts: dict | None = None
) -> ScheduledCertificate:
    """The largest δ-box in E(0) of a clock-scheduled ellipsoid E(t) = {eᵀP(t)e ≤ 1} across the
    impact, P linear on each of N segments of the step (docs/saturation.md §10, (1′)):

        minimise s  s.t.  (P_{j+1} − P_j)/Δt + A_clᵀP + PA_cl ⪯ −εI for P ∈ {P_j, P_{j+1}} and
                          the 8 vertices A_cl of the box of μ(t) over segment j,
                          [[P, Kᵀ], [K, ū_j²]] ⪰ 0 at both ends (ū_j = min ū on the segment),
                          Ξᵀ P_0 Ξ ⪯ P_N,   (Jc)ᵀ P_0 (Jc) ≤ s at the δ-box corners;   r = 1/√s.

    The decay expression is affine in P(t) and in A(μ), so the vertex-end pairs cover the whole
    segment; V(t, e(t)) is non-increasing, so E(t) holds the error, the torque stays unsaturated
    (frozen α, β: first order without c(t)), and V(0, ·) does not grow across the impact.

    Returns:
      :class:`ScheduledCertificate` (status "certified" only after :func:`check_scheduled`).
    """
    t0 = time.perf_counter()
    vd.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    vd.instance("wm", wm, WalkingModel, "a WalkingModel (see walking_model)")
    segments = vd.count("segments", segments)
    K = vd.gain(K)
    Acl, ub = _segment_data(g, K, wm, segments)
    N = segments
    M = wm.Xi @ step_transitions(g, K)[-1]
    d = step_scales(M, STEP_LAMBDA)
    D, Di = np.diag(d), np.diag(1 / d)
    sdp = _scheduled_sdp(N)
    p = sdp.par
    At = np.einsum("ij,nmjk,kl->nmil", Di, Acl, D)  # (N, 8, 4, 4)
    p["At"].value = At.reshape(-1, 4)
    p["inv_dt"].value = N / wm.T
    p["ub2"].value = ub**2 * (1 - EPS_BOUND)
    p["kd"].value = (K * d)[None]
    p["Xt"].value = Di @ wm.Xi @ D
    v = Di @ (wm.J @ CORNERS[:2].T)  # (4, 2)
    p["L"].value = np.einsum("ic,jc->cij", v, v).reshape(2, 16)
    p["eps"].value = strict_margin(At)
    prob, Ps, s = sdp.problem, sdp.var["P"], sdp.var["s"]
    status, msg = solve(prob, solver_opts)
    if not status.ok or s.value is None:
        st = Status.of_outcome(status)
        dt = time.perf_counter() - t0
        return ScheduledCertificate.failed(st, segments=N, solve_s=dt, message=f"{st} {msg}")
    P = np.stack([Di @ (0.5 * (p.value + p.value.T)) @ Di for p in Ps])
    if not np.all(np.isfinite(P)) or not all(np.min(np.linalg.eigvalsh(D @ p @ D)) > 0 for p in P):
        dt = time.perf_counter() - t0
        return ScheduledCertificate.failed(
            Status.SOLVER_ERROR, segments=N, solve_s=dt, message="P not ≻ 0"
        )
    radius = (1.0 - RADIUS_SHRINK) * box_radius(P[0], wm.J)
    decay, inc, imp, step, cor = check_scheduled(P, Acl, ub, K, M, wm.Xi, wm.J, wm.T, radius, d)
    ok = decay < 0 and inc <= 1 and imp <= 1 and step < 1 and cor <= 1
    msg = (
        ""
        if ok
        else f"numpy re-check failed (decay {decay:.3g}, inclusion {inc:.6f}, impact {imp:.6f})"
    )
    return ScheduledCertificate(
        status=Status.CERTIFIED if ok else Status.CHECK_FAILED,
        P=P if ok else None,
        radius=float(radius) if ok else 0.0,
        P_delta=delta_section(P[0], wm.J) if ok else None,
        step_factor=step,
        decay=decay,
        inclusion=inc,
        impact=imp,
        segments=N,
        solve_s=time.perf_counter() - t0,
        message=msg,
    )
