"""Certified regions of initial errors under the torque limit: saturation-aware LMIs.

docs/saturation.md derives the model. Along the reference (α, β frozen at x_ref(t), first order
in e), the saturated loop in the error coordinates e = ξ − ξ_ref is

    ė = (A(μ) + BK) e − B ψ(K e),

with ψ a dead-zone in w units whose thresholds are at least ū = min_t |α_ref(t)| (u_max −
|τ_ref(t)|) (:func:`saturation_model`): no saturation while |K e| ≤ ū. Initial velocity errors
dq(0) = dq_ref(0)·(1 + δ) enter exactly linearly, e(0) = J δ (:func:`initial_error_map`).

Two certificates for a gain K, each an ellipsoid E = {eᵀPe ≤ 1} on which V = eᵀPe decays at a
stated rate, V̇ ≤ −rate·V, at every polytope vertex A_i = A(μ_i) (docs/saturation.md §4):

- ``linear`` (:func:`certify_linear`): E inside the linear region, max_E |K e| ≤ ū, and
  (A_i + BK)ᵀP + P(A_i + BK) + rate·P ≺ 0;
- ``sector`` (:func:`certify_sector`): the generalised sector condition (Gomes da Silva &
  Tarbouriech 2005): for G ∈ R^{1×4}, ψ(Ke)(ψ(Ke) − Ge) ≤ 0 whenever |(K − G)e| ≤ ū, so with
  a multiplier T > 0, E ⊂ {|(K − G)e| ≤ ū} and
  [[(A_i+BK)ᵀP + P(A_i+BK) + rate·P, −PB + GᵀT], [−BᵀP + TG, −2T]] ≺ 0
  certify V̇ ≤ −rate·V on E although the torque saturates there.

Each maximises the radius r of the δ-box |δ|∞ ≤ r with J·[−r, r]² ⊂ E (its corners suffice by
convexity; by the symmetry of E two of them). Solved in Q = P⁻¹ (Q-form LMIs, W = GQ,
S = T⁻¹; the synthesis :func:`design` also takes Y = KQ as variable) with cvxpy + CLARABEL in a
diagonally scaled basis, iterated as the designs of :mod:`jaxacro.lmi`. Nothing is called
certified until :func:`check` — numpy only, no solver — has re-checked P ≻ 0, the decay at every
vertex (and at dense samples of μ(t)), the region inclusion and the box corners; the reported
radius is recomputed from P and shrunk by 1e-9 relative so the corners lie strictly inside.

:func:`plant_check` simulates the nonlinear saturated Acrobot (``jaxacro.rollout``, located
switches) from initial errors inside the certified δ-ellipse and reports what succeeds and why
the rest fails.

The walking certificates (docs/saturation.md §10) are in :mod:`jaxacro.walking.certify`; they
pass a gait's step here as a :class:`Track` (``walking.certify.gait_track``).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from . import montecarlo as mc
from . import rollout as ro
from . import validate as vd
from .errordyn import B_ERR, error_matrices
from .errors import InputError, Status, check_status, require_certified
from .lmi import lqr, lyapunov_start, solve, whitened_max_eig
from .model import Params
from .reference import Reference, reference_state
from .saturation import (
    SaturationModel,
    Track,
    initial_error_map,
    saturation_model,
    torque_sensitivity,
    track,
)

__all__ = [
    "DEFAULT_RATE",
    "SaturationModel",
    "saturation_model",
    "initial_error_map",
    "torque_sensitivity",
    "neglected_torque",
    "Check",
    "EllipsoidCertificate",
    "check",
    "box_radius",
    "delta_section",
    "certify_linear",
    "certify_sector",
    "design",
    "PlantCheck",
    "sample_ellipse",
    "plant_check",
    "region_constraints",
    "impact_growth",
    "Track",
    "track",
]  # and the building blocks of walking.certify: CORNERS, SDP, certify_ellipsoid, delta_starts, ...

# Default decay rate of V [1/s]. The common quadratic Lyapunov functions of the Table 1 gains
# decay slowly on the hull (largest rates ≈ 0.07 /s for H2-sampling, 0.6–1.6 /s for the others;
# docs/saturation.md §4), so the stated rate is small: E is invariant and V strictly decays.
DEFAULT_RATE = 0.01
# Strictness margins of the SDPs (well above CLARABEL's 1e-9 tolerances): the decay LMIs are
# ⪯ −EPS_LMI·I in the scaled basis, the inclusion and corner bounds are 1 − EPS_BOUND.
EPS_LMI = 1e-7
EPS_BOUND = 1e-6
RADIUS_SHRINK = 1e-9  # the reported radius is (1 − RADIUS_SHRINK)·(largest radius for P)
KINDS = ("linear", "sector")

# The two δ-box corners that matter (E is symmetric: −c is in E iff c is).
CORNERS = np.array([[1.0, 1.0], [1.0, -1.0]])


# ----------------------------------------------------------------------------------------------
# The torque limit in the error coordinates (jaxacro.saturation; re-exported here)


def _sat(sat) -> SaturationModel:
    return vd.instance("sat", sat, SaturationModel, "a SaturationModel (see saturation_model)")


def neglected_torque(P, c) -> float:
    """max over t and over E = {eᵀPe ≤ 1} of |c(t) e| = max_t sqrt(c(t) P⁻¹ c(t)ᵀ) [Nm]: the
    largest first-order torque change on E that the frozen-α, β model leaves out."""
    t, Pt = unit_diag(vd.pd_matrix("P", P))
    c = np.asarray(vd.batch("c", c, 4))
    L = np.linalg.cholesky(Pt)
    z = np.linalg.solve(L, (np.asarray(c) * t[None]).T)
    return float(np.max(np.linalg.norm(z, axis=0)))


# ----------------------------------------------------------------------------------------------
# The independent check (numpy only)


class Check(NamedTuple):
    """The numpy re-check of a certificate (no solver involved).

    Fields:
      certified: every condition below holds strictly.
      p_min: λmin of P in the basis where P has unit diagonal (> 0).
      rate_vertices: the decay rate the certificate achieves, min over vertices, i.e. the largest
        ρ for which the vertex LMIs hold (linear: −λmax(M_i, P), M_i = A_clᵀP + PA_cl; sector:
        −λmax(M_i + Z, P), Z = (PB − GᵀT)(PB − GᵀT)ᵀ/(2T), the Schur complement of the
        −2T block); must exceed the stated rate.
      rate_samples: the same at the μ samples (nan if none were given).
      inclusion: max_E |h e| / ū = sqrt(h P⁻¹ hᵀ)/ū with h = K (linear) or K − G (sector); ≤ 1.
      corners: r² max_c (Jc)ᵀP(Jc) over the δ-box corners c; ≤ 1.
      n_checked: number of decay matrices checked (vertices + samples).
    """

    certified: bool
    p_min: float
    rate_vertices: float
    rate_samples: float
    inclusion: float
    corners: float
    n_checked: int

    def require(self) -> Check:
        """Return self if certified, else raise :class:`LMISolverError` (check_failed)."""
        detail = f"(rate {self.rate_vertices:.3g}, inclusion {self.inclusion:.6f}, corners "
        return require_certified(self, "satcert.check", detail + f"{self.corners:.6f})")

    status = check_status


def strict_margin(At, eps: float = EPS_LMI) -> float:
    """eps·max(1, max_i ‖Ã_i‖₂): the margin of the scaled decay LMIs (⪯ −margin·I), above the
    solver's tolerance whatever the size of the scaled vertex matrices Ã_i (..., 4, 4)."""
    return eps * max(1.0, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))


def unit_diag(P):
    """(t, P̃) with P̃ = diag(t) P diag(t) of unit diagonal (t = 1/sqrt(diag P))."""
    t = 1.0 / np.sqrt(np.abs(np.diag(P)))
    Pt = P * np.outer(t, t)
    return t, 0.5 * (Pt + Pt.T)


def decay_rates(P, Acl, G=None, T=None) -> np.ndarray:
    """Achieved decay rate of each closed-loop matrix (see :class:`Check`), in the unit-diagonal
    basis of P (a congruence: Sylvester's law keeps the signs, and the eigenvalues are accurate
    although P spans decades)."""
    t, Pt = unit_diag(P)
    At = Acl * (t[None, :] / t[:, None])[None]  # diag(t)⁻¹ Acl diag(t)
    Mt = np.swapaxes(At, -1, -2) @ Pt + Pt @ At
    if G is not None:
        z = t * (P @ B_ERR[:, 0] - G * T)  # diag(t)(PB − GᵀT)
        Mt = Mt + np.outer(z, z)[None] / (2.0 * T)
    return -whitened_max_eig(Mt, Pt)


def impact_growth(P, Xi) -> float:
    """λmax(ΞᵀPΞ, P): the largest factor by which the impact Ξ multiplies V = eᵀPe
    (docs/saturation.md §10)."""
    t, Pt = unit_diag(vd.pd_matrix("P", P))
    Xi = np.asarray(vd.matrix("Xi", Xi, 4))
    Xt = np.asarray(Xi) * (t[None, :] / t[:, None])  # diag(t)⁻¹ Ξ diag(t)
    return float(whitened_max_eig(Xt.T @ Pt @ Xt, Pt))


def box_radius(P, J) -> float:
    """Largest r with J·[−r, r]² ⊂ {eᵀPe ≤ 1}: 1 / max over the corners c of sqrt((Jc)ᵀP(Jc))."""
    Pd = delta_section(P, J)
    q = np.einsum("ci,ij,cj->c", CORNERS, Pd, CORNERS)
    return float(1.0 / np.sqrt(np.max(q)))


def delta_section(P, J) -> np.ndarray:
    """P_δ = JᵀPJ (2, 2): the δ with J δ ∈ E form the ellipse δᵀP_δδ ≤ 1 (E's section)."""
    P = vd.pd_matrix("P", P)
    J = vd.error_map(J)
    Pd = J.T @ P @ J
    return 0.5 * (Pd + Pd.T)


def check(
    K,
    P,
    vertices,
    J,
    sat: SaturationModel,
    rate: float,
    radius: float,
    G=None,
    T=None,
    samples=None,
) -> Check:
    """Re-check a certificate with numpy; docs/saturation.md §5.

    Linear (G = T = None): P ≻ 0; (A_i + BK)ᵀP + P(A_i + BK) + rate·P ≺ 0 at every vertex (and
    sample); K P⁻¹ Kᵀ ≤ ū²; r²(Jc)ᵀP(Jc) ≤ 1 at the δ-box corners. Sector (G (4,), T > 0): the
    5×5 vertex LMIs [[M_i + rate·P, −PB + GᵀT], [·, −2T]] ≺ 0 and (K − G)P⁻¹(K − G)ᵀ ≤ ū²
    instead. With the first-order model, the inclusion is checked for every row k of ``sat``:
    (K + F_k − G)P⁻¹(K + F_k − G)ᵀ ≤ ū_k².

    Args:
      K: (4,); P: (4, 4); vertices: (m, 3) μ-vertices; J: (4, 2); sat: the saturation model;
      rate: the stated decay rate [1/s]; radius: the claimed box radius r; G: (4,) or None;
      T: the sector multiplier (> 0) or None; samples: optional (n, 3) μ samples.
    Returns:
      :class:`Check`.
    """
    K = vd.gain(K)
    J = vd.error_map(J)
    sat = _sat(sat)
    rate = vd.decay_rate(rate)
    P = np.asarray(vd.matrix("P", P, 4))
    radius = vd.number("radius", radius, nonneg=True)
    P = 0.5 * (P + P.T)
    sector = G is not None
    if sector:
        G = vd.gain(G)
        T = vd.number("T", T)
    sets = [vd.mu_vertices(vertices)]
    if samples is not None:
        sets.append(vd.mu_vertices(samples, "samples"))
    t, Pt = unit_diag(P)
    p_min = float(np.min(np.linalg.eigvalsh(Pt)))
    n = sum(s.shape[0] for s in sets)
    if not (p_min > 0 and np.all(np.diag(P) > 0)) or (sector and not T > 0):
        return Check(
            certified=False,
            p_min=p_min,
            rate_vertices=-np.inf,
            rate_samples=-np.inf,
            inclusion=np.inf,
            corners=np.inf,
            n_checked=n,
        )
    rates = [float(np.min(decay_rates(P, error_matrices(s) + B_ERR @ K[None], G, T))) for s in sets]
    h = K[None] + sat.offsets - (G[None] if sector else 0.0)  # (n_k, 4)
    Lp = np.linalg.cholesky(Pt)
    inc = float(np.max(np.linalg.norm(np.linalg.solve(Lp, (h * t).T), axis=0) / sat.limits))
    cor = float(radius) ** 2 * float(
        np.max(np.einsum("ci,ij,cj->c", CORNERS, J.T @ P @ J, CORNERS))
    )
    ok = (
        all(r > rate for r in rates)
        and inc <= 1.0
        and cor <= 1.0
        and np.isfinite(radius)
        and radius >= 0
    )
    return Check(
        certified=bool(ok),
        p_min=p_min,
        rate_vertices=rates[0],
        rate_samples=rates[1] if len(rates) > 1 else float("nan"),
        inclusion=inc,
        corners=cor,
        n_checked=n,
    )


# ----------------------------------------------------------------------------------------------
# Certificates (cvxpy + CLARABEL, scaled basis, checked by numpy)


@dataclasses.dataclass(frozen=True)
class EllipsoidCertificate:
    """A certified ellipsoid E = {eᵀPe ≤ 1} for gain K under the torque limit (immutable).

    Attributes:
      kind: "linear" or "sector".
      status: a :class:`Status`, ``CERTIFIED``, ``INFEASIBLE``, ``SOLVER_ERROR`` or
        ``CHECK_FAILED`` (a ``str``: it serialises as "certified", ...).
      K: (4,) gain, u = K e.
      P: (4, 4) or None; V = eᵀPe in the error coordinates e = ξ − ξ_ref.
      rate: the stated decay rate [1/s]: V̇ ≤ −rate·V on E at every vertex.
      radius: the certified δ-box radius r (|δ|∞ ≤ r ⇒ J δ ∈ E); 0 unless certified.
      G: (4,) sector gain (sector only, else None); T: the sector multiplier (sector only).
      u_max, w_limit: the torque limit [Nm] and ū [w units] of the saturation model.
      P_delta: (2, 2) JᵀPJ, E's section in the (δ1, δ2) plane, or None.
      check: the numpy :class:`Check` (None without a solution).
      n_vertices, n_passes, solve_s: problem size, scaled solves, wall time [s].
      message: why nothing is certified, if so.
      model: the saturation model's ``model`` ("frozen" or "first_order").
    """

    kind: str
    status: Status
    K: np.ndarray
    P: np.ndarray | None
    rate: float
    radius: float
    G: np.ndarray | None
    T: float | None
    u_max: float
    w_limit: float
    P_delta: np.ndarray | None
    check: Check | None
    n_vertices: int
    n_passes: int
    solve_s: float
    message: str = ""
    model: str = "frozen"

    @property
    def certified(self) -> bool:
        """``status`` is ``CERTIFIED`` (the numpy :func:`check` confirmed the solve)."""
        return self.status is Status.CERTIFIED

    def require(self) -> EllipsoidCertificate:
        """Return self if certified, else raise LMIInfeasibleError / LMISolverError."""
        return require_certified(self, f"{self.kind} certificate")


def outcome(status: Status) -> Status:
    """A certificate's status when nothing passed the numpy check: the solver said infeasible,
    or it returned a point that failed the check, or it failed."""
    if status is Status.INFEASIBLE:
        return Status.INFEASIBLE
    return Status.CHECK_FAILED if status.ok else Status.SOLVER_ERROR


def neg_def(M, eps):
    """M ⪯ −eps·I for a (symmetric) cvxpy block, symmetrised explicitly (eps a Parameter)."""
    return 0.5 * (M + M.T) << -eps * np.eye(M.shape[0])


class SDP(NamedTuple):
    """A compiled scaled SDP (DPP: new data only set Parameters, nothing is recompiled)."""

    problem: cp.Problem
    par: dict
    var: dict


@functools.lru_cache(maxsize=16)
def _sdp(m: int, kind: str, synth: bool, nk: int, impact: bool = False) -> SDP:
    """The scaled SDP for m vertices and nk inclusion rows (docs/saturation.md §4–§5), built once
    per (m, kind, synth, nk).

    Basis: Q = D Q̃ D (D = diag d), W = GQ = ū ŵ D, Y = KQ = ū ŷ D, S = T⁻¹ = ū d4 ŝ, and the
    congruences diag(D⁻¹, 1/ū) of the 5×5 blocks, so that the constraints read

      [[C_i + C_iᵀ + rate·Q̃, ŵᵀ − ŝ e4], [·, −2ŝ d4/ū]] ⪯ −ε I      (sector; linear: C_i + C_iᵀ
                                                                      + rate·Q̃ ⪯ −ε I)
      [[Q̃, hᵀ], [h, 1 − ε']] ⪰ 0,   [[1 − ε', r ṽᵀ], [r ṽ, Q̃]] ⪰ 0,  ṽ = D⁻¹ J c,

    with C_i = Ã_i Q̃, Ã_i = D⁻¹(A_i + BK)D, and h = (KD/ū)Q̃ (− ŵ) for a given K;
    with ``impact`` also [[γ Q̃, Ξ̃ Q̃], [Q̃ Ξ̃ᵀ, Q̃]] ⪰ 0, Ξ̃ = D⁻¹ΞD (Ξ Q Ξᵀ ⪯ γ Q, §10);
    C_i = Ã_i Q̃ + (ū/d4) e4 ŷ, Ã_i = D⁻¹A_iD, and h = ŷ (− ŵ) for the synthesis; maximise r.
    For each inclusion row k (offset F_k, limit ū_k) h_k = s_k(h + (F_kD/ū)Q̃), s_k = ū/ū_k:
    the parameters are rows_k = s_k(K + F_k)D/ū (given K) or s_k F_k D/ū (synthesis) and s_k.
    """
    e4 = np.array([[0.0], [0.0], [0.0], [1.0]])
    sector = kind == "sector"
    par = {
        "At": cp.Parameter((4 * m, 4), name="At"),
        "rate": cp.Parameter(nonneg=True, name="rate"),
        "eps": cp.Parameter(nonneg=True, name="eps"),
        "v": cp.Parameter((4, 2), name="v"),
    }
    var = {"Qt": cp.Variable((4, 4), symmetric=True, name="Qt"), "r": cp.Variable(name="r")}
    Qt, r = var["Qt"], var["r"]
    par["rows"] = cp.Parameter((nk, 4), name="rows")
    par["sk"] = cp.Parameter(nk, nonneg=True, name="sk")
    if synth:
        par["ub_d4"] = cp.Parameter(nonneg=True, name="ub_d4")
        var["yh"] = cp.Variable((1, 4), name="yh")
    if sector:
        par["d4_ub"] = cp.Parameter(nonneg=True, name="d4_ub")
        var["wh"] = cp.Variable((1, 4), name="wh")
        var["sh"] = cp.Variable(name="sh")
    cons = [Qt >> EPS_LMI * np.eye(4)]
    for i in range(m):
        C = par["At"][4 * i : 4 * i + 4, :] @ Qt
        if synth:
            C = C + par["ub_d4"] * (e4 @ var["yh"])
        top = C + C.T + par["rate"] * Qt
        if sector:
            off = var["wh"].T - var["sh"] * e4
            corner = cp.reshape(-2.0 * par["d4_ub"] * var["sh"], (1, 1), order="C")
            cons.append(neg_def(cp.bmat([[top, off], [off.T, corner]]), par["eps"]))
        else:
            cons.append(neg_def(top, par["eps"]))
    one = np.array([[1.0 - EPS_BOUND]])
    for k in range(nk):
        h = par["rows"][k : k + 1, :] @ Qt
        if synth:
            h = h + par["sk"][k] * var["yh"]
        if sector:
            h = h - par["sk"][k] * var["wh"]
        cons.append(cp.bmat([[Qt, h.T], [h, one]]) >> 0)
    for j in range(2):
        v = cp.reshape(par["v"][:, j], (4, 1), order="C")
        cons.append(cp.bmat([[one, r * v.T], [r * v, Qt]]) >> 0)
    if impact:
        par["Xi"] = cp.Parameter((4, 4), name="Xi")
        par["gamma"] = cp.Parameter(nonneg=True, name="gamma")
        XQ = par["Xi"] @ Qt
        cons.append(cp.bmat([[par["gamma"] * Qt, XQ], [XQ.T, Qt]]) >> 0)
    prob = cp.Problem(cp.Maximize(r), cons)
    return SDP(prob, par, var)


def _solve_scaled(A_all, J, K, sat, rate, kind, d, solver_opts, impact=None):
    """Set the parameters of the cached SDP for the scaling d and solve it.

    Returns (status, message, recovered (Q, P, K, G, T) or None)."""
    synth = K is None
    ub = sat.w_limit
    nk = sat.offsets.shape[0]
    sdp = _sdp(A_all.shape[0], kind, synth, nk, impact is not None)
    Di, D = np.diag(1.0 / d), np.diag(d)
    At = np.einsum("ij,njk,kl->nil", Di, A_all if synth else A_all + B_ERR @ K[None], D)
    p = sdp.par
    p["At"].value = At.reshape(-1, 4)
    p["rate"].value = rate
    p["eps"].value = strict_margin(At)
    p["v"].value = Di @ (J @ CORNERS.T)
    sk = ub / np.asarray(sat.limits)
    p["sk"].value = sk
    p["rows"].value = sk[:, None] * ((0.0 if synth else K[None]) + sat.offsets) * d[None] / ub
    if synth:
        p["ub_d4"].value = ub / d[3]
    if kind == "sector":
        p["d4_ub"].value = d[3] / ub
    if impact is not None:
        p["Xi"].value = Di @ impact[0] @ D
        p["gamma"].value = impact[1] * (1.0 - EPS_BOUND)
    status, msg = solve(sdp.problem, solver_opts)
    v = sdp.var
    if not status.ok or v["Qt"].value is None:
        return status, msg, None
    try:
        Qs = 0.5 * (v["Qt"].value + v["Qt"].value.T)
        Qsi = np.linalg.inv(Qs)
    except np.linalg.LinAlgError:
        return Status.SOLVER_ERROR, "singular Q", None
    Q = D @ Qs @ D
    P = Di @ Qsi @ Di
    Kn = K if not synth else ub * (v["yh"].value.reshape(4) @ Qsi) / d
    G = T = None
    if kind == "sector":
        G = ub * (v["wh"].value.reshape(4) @ Qsi) / d
        s = float(v["sh"].value)
        T = 1.0 / (ub * d[3] * s) if s > 0 else float("nan")
    return status, msg, (Q, 0.5 * (P + P.T), np.asarray(Kn, dtype=np.float64), G, T)


def start_scaling(A_all, K, ub, rate) -> np.ndarray:
    """d = sqrt(diag Q0): Q0 solves (A + BK + rate/2)Q0 + Q0(·)ᵀ = −I at the mean vertex (for
    the synthesis K is the LQR gain there), scaled so that K Q0 Kᵀ = ū² (E touches the region)."""
    A0 = A_all.mean(axis=0)
    if K is None:
        K, _ = lqr(A0)
    Acl = A0 + B_ERR @ K[None] + 0.5 * rate * np.eye(4)
    Q0 = lyapunov_start(sla.solve_continuous_lyapunov, Acl, -np.eye(4))
    Q0 = np.eye(4) if Q0 is None else Q0
    kq = float(K @ Q0 @ K)
    c = ub / np.sqrt(kq) if kq > 0 else 1.0
    return np.sqrt(np.diag(Q0)) * c


def certify_ellipsoid(
    kind,
    K,
    vertices,
    J,
    sat,
    rate=DEFAULT_RATE,
    samples=None,
    max_passes: int = 3,
    solver_opts: dict | None = None,
    impact=None,
) -> EllipsoidCertificate:
    """Scaled solves, rescaled from each solution; the best (largest r) that passes
    :func:`check` is returned, else the reason why none did. ``impact`` = (Ξ, γ) adds
    Ξ Q Ξᵀ ⪯ γ Q (docs/saturation.md §10), re-checked as :func:`impact_growth` ≤ γ."""
    t0 = time.perf_counter()
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}")
    K = None if K is None else vd.gain(K)
    V = vd.mu_vertices(vertices)
    J = vd.error_map(J)
    sat = _sat(sat)
    rate = vd.decay_rate(rate)
    if samples is not None:
        samples = vd.mu_vertices(samples, "samples")
    if not (isinstance(max_passes, int) and max_passes >= 1):
        raise InputError(f"max_passes must be a positive integer, got {max_passes!r}")
    A_all = error_matrices(V)
    ub = sat.w_limit
    d = start_scaling(A_all, K, ub, rate)
    if impact is not None:
        impact = (np.asarray(impact[0], dtype=np.float64), float(impact[1]))
    best, status, msg, n = None, Status.SOLVER_ERROR, "", 0
    for n in range(1, max_passes + 1):
        status, msg, sol = _solve_scaled(A_all, J, K, sat, rate, kind, d, solver_opts, impact)
        if sol is None:
            break
        Q, P, Kn, G, T = sol
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Kn))):
            status, msg = Status.SOLVER_ERROR, "non-finite solution"
            break
        radius = (1.0 - RADIUS_SHRINK) * box_radius(P, J) if np.all(np.diag(P) > 0) else 0.0
        chk = check(Kn, P, V, J, sat, rate, radius, G, T, samples)
        growth = impact_growth(P, impact[0]) if impact is not None and chk.certified else 0.0
        if impact is not None and chk.certified and not growth <= impact[1]:
            chk = chk._replace(certified=False)
            msg = f"numpy re-check failed (impact growth {growth:.6g} > {impact[1]:.6g})"
        elif chk.certified:
            prev = best[1] if best is not None else None
            if best is None or radius > best[1]:
                best = (P, radius, Kn, G, T, chk)
            if prev is not None and abs(radius - prev) <= 1e-4 * radius:
                break
        elif best is None:
            msg = (
                f"numpy re-check failed (rate {chk.rate_vertices:.3g} vs {rate:.3g}, "
                f"inclusion {chk.inclusion:.6f}, corners {chk.corners:.6f})"
            )
        dq = np.diag(Q)
        if not np.all(dq > 0):
            break
        d = np.sqrt(dq)
    elapsed = time.perf_counter() - t0
    Kout = np.zeros(4) if K is None and best is None else (best[2] if best else K)
    given = {
        "kind": kind,
        "rate": rate,
        "u_max": sat.u_max,
        "w_limit": ub,
        "n_vertices": V.shape[0],
        "n_passes": n,
        "solve_s": elapsed,
        "model": sat.model,
    }
    if best is None:
        # the solver returned a point that the numpy check refused, or said infeasible, or failed
        st = outcome(status)
        if st is Status.INFEASIBLE:
            msg = f"no ellipsoid satisfies the {kind} conditions at rate {rate:g}/s {msg}"
        elif not msg:
            msg = f"CLARABEL status {status!r}"
        return EllipsoidCertificate(
            **given,
            status=st,
            K=Kout,
            P=None,
            radius=0.0,
            G=None,
            T=None,
            P_delta=None,
            check=None,
            message=msg,
        )
    P, radius, Kn, G, T, chk = best
    return EllipsoidCertificate(
        **given,
        status=Status.CERTIFIED,
        message="",
        K=Kn,
        G=G,
        T=T,
        check=chk,
        P=P,
        P_delta=delta_section(P, J),
        radius=float(radius),
    )


def certify_linear(
    K,
    vertices,
    J,
    sat: SaturationModel,
    rate: float = DEFAULT_RATE,
    samples=None,
    max_passes: int = 3,
    solver_opts: dict | None = None,
) -> EllipsoidCertificate:
    """The largest δ-box certified without saturation on E (docs/saturation.md §4, (a)).

    maximise r  s.t.  (A_i + BK)Q + Q(A_i + BK)ᵀ + rate·Q ≺ 0 for every vertex i,
                      [[Q, QKᵀ], [KQ, ū²]] ⪰ 0  (max_E |K e| ≤ ū),
                      [[1, r cᵀJᵀ], [r Jc, Q]] ⪰ 0 at the δ-box corners c;   P = Q⁻¹.

    Args:
      K: gain (4,), u = K e.
      vertices: (m, 3) μ-vertices of a polytope containing μ(t).
      J: (4, 2), e(0) = J δ (:func:`initial_error_map`).
      sat: :func:`saturation_model` at the torque limit.
      rate: stated decay rate [1/s] (V̇ ≤ −rate·V on E).
      samples: optional (n, 3) μ(t) samples at which :func:`check` also verifies the decay.
      max_passes: rescaled solves; solver_opts: CLARABEL settings (default ``lmi.CLARABEL_OPTS``).
    Returns:
      :class:`EllipsoidCertificate` (status "certified" only after the numpy :func:`check`).
    Raises:
      InputError: malformed K, vertices, J, rate or sat.
    """
    return certify_ellipsoid("linear", K, vertices, J, sat, rate, samples, max_passes, solver_opts)


def certify_sector(K, vertices, J, sat: SaturationModel, rate=DEFAULT_RATE, **options):
    """The largest δ-box certified with saturation allowed on E, by the generalised sector
    condition (Gomes da Silva & Tarbouriech 2005; docs/saturation.md §4, (b)).

    maximise r  s.t.  [[(A_i+BK)Q + Q(A_i+BK)ᵀ + rate·Q, Wᵀ − BS], [W − SBᵀ, −2S]] ≺ 0 ∀ i,
                      [[Q, (KQ − W)ᵀ], [KQ − W, ū²]] ⪰ 0,  the corner LMIs;
    with P = Q⁻¹, G = W Q⁻¹ and the multiplier T = S⁻¹. Args (``options``: samples,
    max_passes, solver_opts) and Returns as :func:`certify_linear`.
    """
    return certify_ellipsoid("sector", K, vertices, J, sat, rate, **options)


def design(vertices, J, sat: SaturationModel, rate=DEFAULT_RATE, kind="sector", **options):
    """Saturation-aware synthesis: the gain of largest certified δ-box (docs/saturation.md §6).

    The LMIs of :func:`certify_sector` (or :func:`certify_linear`) with Y = KQ as a further
    variable, jointly convex in (Q, Y, W, S, r): A_iQ + BY + (·)ᵀ replaces (A_i + BK)Q + (·)ᵀ and
    Y − W (or Y) the inclusion row; K = Y Q⁻¹. Returns the :class:`EllipsoidCertificate` of the
    design itself (K in ``.K``); re-certify K with :func:`certify_sector` on another polytope.
    ``options``: samples, max_passes, solver_opts as :func:`certify_linear`.
    """
    return certify_ellipsoid(kind, None, vertices, J, sat, rate, **options)


# ----------------------------------------------------------------------------------------------
# Honesty check on the nonlinear saturated plant


def sample_ellipse(P_delta, n: int, seed: int, boundary_fraction: float = 0.25) -> np.ndarray:
    """n relative velocity errors δ in the ellipse δᵀP_δδ ≤ 1, boundary included.

    The first round(boundary_fraction·n) lie on the boundary (angles uniform), the rest are
    uniform in the area: δ = L⁻ᵀ u with P_δ = L Lᵀ and u uniform in the unit disc.

    Returns:
      δ, shape (n, 2).
    """
    n, seed = vd.count("n", n), vd.count("seed", seed, lo=0)
    boundary_fraction = vd.number("boundary_fraction", boundary_fraction, lo=0.0, hi=1.0)
    Pd = np.asarray(vd.matrix("P_delta", P_delta, 2, symmetric_pd=True))
    rng = np.random.default_rng(seed)
    nb = int(round(boundary_fraction * n))
    rad = np.concatenate([np.ones(nb), np.sqrt(rng.uniform(0.0, 1.0, n - nb))])
    ang = rng.uniform(0.0, 2 * np.pi, n)
    u = rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    L = np.linalg.cholesky(0.5 * (Pd + Pd.T))
    return np.linalg.solve(L.T, u.T).T


def delta_starts(P_delta, radius, n, seed, boundary_fraction) -> np.ndarray:
    """The four δ-box corners radius·(±1, ±1), then n − 4 points of the ellipse (n, 2)."""
    corners = radius * np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    rest = sample_ellipse(P_delta, n - 4, seed, boundary_fraction) if n > 4 else []
    return np.concatenate([corners, np.reshape(rest, (-1, 2))])


class PlantCheck(NamedTuple):
    """Simulations of the nonlinear saturated loop from inside a certified region.

    Fields (arrays have shape (n,)):
      n, success_rate: number of initial errors and the share that succeeds (criterion of
        ``rollout.tracks``: no flag and ‖x(T) − x_ref(T)‖∞ ≤ ‖x(0) − x_ref(0)‖∞ + tol).
      delta: (n, 2) the initial relative velocity errors (box corners first, then the ellipse).
      success: bool per case.
      failed: any rollout flag (singular / nonfinite / fell).
      v0, v_max, v_final: V(e) = eᵀPe at t = 0, its maximum over the step, and at T.
      stayed: max_t V(e(t)) ≤ V(e(0))·(1 + 1e-6), the certificate's claim for the model (V
        non-increasing, so e stays in E); decayed: V(e(T)) ≤ exp(−rate·T)·V(e(0))·(1 + 1e-6).
      saturated: the torque reached ±u_max somewhere on the step.
      final_error, initial_error: ‖x(T) − x_ref(T)‖∞, ‖x(0) − x_ref(0)‖∞.
      success_unsaturated: the same criterion without the torque limit (None if not run):
        separates what the limit breaks from what the loop misses anyway.
      reasons: counts of why cases fail (see :func:`plant_check`).
    """

    n: int
    success_rate: float
    delta: np.ndarray
    success: np.ndarray
    failed: np.ndarray
    v0: np.ndarray
    v_max: np.ndarray
    v_final: np.ndarray
    stayed: np.ndarray
    decayed: np.ndarray
    saturated: np.ndarray
    final_error: np.ndarray
    initial_error: np.ndarray
    success_unsaturated: np.ndarray | None
    reasons: dict


def plant_check(
    plant: Params,
    ref: Reference,
    cert: EllipsoidCertificate,
    n: int = 64,
    seed: int = 0,
    *,
    cfg: ro.RolloutConfig = ro.MONTE_CARLO,
    boundary_fraction: float = 0.25,
    rho: float = ro.RHO,
    tol: float = mc.DEFAULT_TOL,
    unsaturated: bool = True,
) -> PlantCheck:
    """Simulate the saturated Acrobot from errors in a certified region (docs/saturation.md §7).

    Initial errors: the four corners of the certified δ-box r·(±1, ±1), then n − 4 points of
    the δ-ellipse E's section (:func:`sample_ellipse`, a quarter on its boundary). Rollout:
    ``jaxacro.rollout.rollout_batch`` with ±u_max, by default ``rollout.MONTE_CARLO`` (RK4,
    2048 steps, located switches).

    Failure reasons (counted over the failing cases): ``flag`` (the rollout left the regular
    region), ``left_E`` (no flag, but V(e(t)) rose above V(e(0)): the first-order model of the
    certificate does not hold along this trajectory), ``slow`` (V non-increasing as certified,
    but ‖x(T) − x_ref(T)‖∞ exceeds ‖x(0) − x_ref(0)‖∞: the certificate bounds V, not this norm
    over one step).

    Args:
      plant: the model (the controller's and the simulated one).
      ref: the reference step. cert: a certified :class:`EllipsoidCertificate`.
      n: number of initial errors (≥ 4). seed: integer seed of the ellipse samples.
      cfg, boundary_fraction: the rollout settings; the boundary share.
      rho, tol: the success criterion ``rollout.tracks`` (with the Monte-Carlo floor tol).
      unsaturated: also simulate the same initial errors without the limit.
    Returns:
      :class:`PlantCheck`.
    """
    ro.check_model("plant", plant)
    vd.instance("ref", ref, Reference)
    vd.instance("cert", cert, EllipsoidCertificate)
    vd.instance("cfg", cfg, ro.RolloutConfig)
    cert.require()
    n = vd.count("n (initial errors: the 4 box corners and more)", n, lo=4)
    seed = vd.count("seed", seed, lo=0)
    rho, tol = vd.number("rho", rho, nonneg=True), vd.number("tol", tol, nonneg=True)
    unsaturated = vd.flag("unsaturated", unsaturated)
    r = cert.radius
    delta = delta_starts(cert.P_delta, r, n, seed, boundary_fraction)
    x0 = np.asarray(ro.initial_state(ref, delta))
    x_ref = (np.asarray(reference_state(ref, 0.0)), np.asarray(reference_state(ref, ref.T)))

    def simulate(u_max):
        tr = ro.rollout_batch(plant, ref, cert.K, x0, cfg=cfg, u_max=u_max)
        x = np.asarray(tr.x)
        ini = np.max(np.abs(x[:, 0] - x_ref[0]), axis=1)
        fin = np.max(np.abs(x[:, -1] - x_ref[1]), axis=1)
        failed = np.asarray(tr.flags.failed)
        return tr, ini, fin, failed, np.asarray(ro.tracks(failed, fin, ini, rho, tol))

    tr, ini, fin, failed, success = simulate(cert.u_max)
    e = np.asarray(tr.e)
    success_u = simulate(None)[4] if unsaturated else None
    V = np.einsum("bti,ij,btj->bt", e, cert.P, e)
    v0, vmax, vT = V[:, 0], np.max(V, axis=1), V[:, -1]
    stayed = vmax <= v0 * (1 + 1e-6)
    decayed = vT <= np.exp(-cert.rate * ref.T) * v0 * (1 + 1e-6)
    saturated = np.max(np.abs(np.asarray(tr.tau)), axis=1) >= cert.u_max * (1 - 1e-12)
    bad = ~success
    reasons = {
        "flag": int(np.sum(bad & failed)),
        "left_E": int(np.sum(bad & ~failed & ~stayed)),
        "slow": int(np.sum(bad & ~failed & stayed)),
    }
    return PlantCheck(
        n=int(delta.shape[0]),
        success_rate=float(np.mean(success)),
        delta=delta,
        success=success,
        failed=failed,
        v0=v0,
        v_max=vmax,
        v_final=vT,
        stayed=stayed,
        decayed=decayed,
        saturated=saturated,
        final_error=fin,
        initial_error=ini,
        success_unsaturated=success_u,
        reasons=reasons,
    )


# ----------------------------------------------------------------------------------------------
# Keeping the certificate during refinement: constraints for the projector


def region_constraints(vertices, J, sat: SaturationModel, region: float, rate=DEFAULT_RATE):
    """A hook ``extra(Qt, Yh, basis)`` for :class:`jaxacro.lmi.Projector` that keeps the δ-box
    |δ|∞ ≤ ``region`` inside a sector-certified ellipsoid (docs/saturation.md §6).

    The projector's (Q, Y) (Q = T Q̃ T, Y = r Ŷ T in its basis) must then also satisfy the
    synthesis conditions of :func:`design` with the radius fixed: for new variables W, S,
    the 5×5 vertex LMIs [[A_iQ + BY + (·)ᵀ + rate·Q, Wᵀ − BS], [·, −2S]] ≺ 0, the inclusion
    rows [[Q, (Y + F_kQ − W)ᵀ], [·, ū_k²]] ⪰ 0 and [[1, R cᵀJᵀ], [R Jc, Q]] ⪰ 0 at the corners —
    so every projected gain K = Y Q⁻¹ carries a sector certificate of radius ``region``, with
    E = {eᵀQ⁻¹e ≤ 1} its own Lyapunov matrix. Start the projector from such a certificate:
    Q0 = P⁻¹ and Y0 = K Q0 of :func:`certify_sector` with radius ≥ ``region``.

    Args:
      vertices (m, 3); J (4, 2); sat: the saturation model; region: R > 0; rate: ρ [1/s].
    Returns:
      the hook (constants only, so the projection SDP stays DPP).
    """
    V = vd.mu_vertices(vertices)
    J = vd.error_map(J)
    sat = _sat(sat)
    rate = vd.decay_rate(rate)
    if not (np.isfinite(region) and region > 0):
        raise InputError(f"the region radius must be positive, got {region}")
    A_all = error_matrices(V)
    e4 = np.array([[0.0], [0.0], [0.0], [1.0]])

    def extra(Qt, Yh, basis):
        d, r = np.asarray(basis.d), float(basis.r)
        ub = sat.w_limit
        wh = cp.Variable((1, 4), name="sat_wh")
        sh = cp.Variable(name="sat_sh")
        At = np.einsum("ij,njk,kl->nil", np.diag(1 / d), A_all, np.diag(d))
        eps = strict_margin(At)
        cons = [sh >= 0]
        for Ai in At:
            C = Ai @ Qt + (r / d[3]) * (e4 @ Yh)
            top = C + C.T + rate * Qt
            off = wh.T - sh * e4
            corner = cp.reshape(-2.0 * (d[3] / ub) * sh, (1, 1), order="C")
            cons.append(neg_def(cp.bmat([[top, off], [off.T, corner]]), eps))
        one = np.array([[1.0 - EPS_BOUND]])
        sk = ub / np.asarray(sat.limits)
        for k in range(sat.offsets.shape[0]):
            h = sk[k] * ((r / ub) * Yh - wh) + ((sk[k] * sat.offsets[k] * d / ub)[None]) @ Qt
            cons.append(cp.bmat([[Qt, h.T], [h, one]]) >> 0)
        for c in CORNERS:
            v = (region * (J @ c) / d)[:, None]
            cons.append(cp.bmat([[one, v.T], [v, Qt]]) >> 0)
        return cons

    return extra
