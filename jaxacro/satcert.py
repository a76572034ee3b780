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

Walking (docs/saturation.md §10), on a periodic gait of ``jaxacro.gait`` with e⁺ = Ξ e(T) across
the impact (:func:`impact_jacobian`): :func:`certify_across_impact` (one ellipsoid, in-step
sector decay and Ξ Q Ξᵀ ⪯ exp(rate·T) Q, or the least V factor per step when none exists),
:func:`certify_scheduled` (E(t) = {eᵀP(t)e ≤ 1}, P piecewise linear on the step's clock,
ΞᵀP(0)Ξ ⪯ P(T)), :func:`certify_step_map` (first order: M Q Mᵀ ⪯ λ²Q, M = Ξ Φ(T, 0), the
torque unsaturated on Φ(t_k, 0)E), and :func:`walk_check` (``walking.walk_batch`` from inside).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from . import coords, integrators, poincare
from . import montecarlo as mc
from . import rollout as ro
from . import validate as vd
from . import walking as wk
from .errordyn import B_ERR, error_matrices
from .errordyn import mu as mu_of
from .errors import InputError, Status
from .gait import Gait, gait_state, mu_samples, reference_torque_of, step_index, w_ref
from .lmi import lqr, solve, whitened_max_eig
from .model import Params
from .reference import Reference, pseudo_passive_torque, reference_state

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
    "STEP_LAMBDA",
    "WALK_TOL",
    "impact_jacobian",
    "step_transitions",
    "impact_growth",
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
_CORNERS = np.array([[1.0, 1.0], [1.0, -1.0]])


# ----------------------------------------------------------------------------------------------
# The torque limit in the error coordinates


class SaturationModel(NamedTuple):
    """The torque limit ±u_max seen in the error coordinates (docs/saturation.md §2).

    Fields:
      u_max: the torque limit [Nm].
      w_limit: ū = min_t |α_ref(t)| (u_max − |τ_ref(t)|), the guaranteed unsaturated range of
        K e in w units (dξ4/dt) [rad/s⁴-like units of w].
      t_worst: the time [s] at which the minimum is attained.
      t, alpha_ref, tau_ref: the reference nodes (n,), α(x_ref(t)) and τ_ref(t) = −β/α there.
      model: "frozen" (α, β at x_ref: the dead-zone acts on K e) or "first_order" (it acts on
        (K + α_ref c(t)) e, c = ∂τ_pp/∂e; docs/saturation.md §2).
      offsets, limits: the inclusion rows, (n_k, 4) and (n_k,): E must lie in
        |(K + offsets_k − G) e| ≤ limits_k for every k (G = 0 for the linear region). Frozen:
        one row, offset 0, limit ū; first-order: α_ref c and |α_ref|(u_max − |τ_ref|) at every
        ``every``-th node.
    """

    u_max: float
    w_limit: float
    t_worst: float
    t: np.ndarray
    alpha_ref: np.ndarray
    tau_ref: np.ndarray
    model: str = "frozen"
    offsets: np.ndarray = np.zeros((1, 4))
    limits: np.ndarray | None = None


@jax.jit
def _alphas(p: Params, xs):
    return jax.vmap(lambda x: coords.alpha(p, x))(xs)


class _Track(NamedTuple):
    """What the saturation model needs of a reference step or a gait's step: the model, the
    nodes t (n,), x (n, 4), τ_ref (n,) and w_ref (n,) over [0, T]."""

    params: Params
    t: np.ndarray
    x: np.ndarray
    tau: np.ndarray
    w: np.ndarray


def _track(ref) -> _Track:
    """The reference step (w_ref = 0) or the step of a :class:`jaxacro.gait.Gait` (nodes up to
    T; w_ref the gait's polynomial)."""
    vd.instance("ref", ref, (Reference, Gait), "a reference.Reference or a gait.Gait")
    if isinstance(ref, Gait):
        n = step_index(ref) + 1
        t = ref.t[:n]
        return _Track(
            params=ref.walker, t=t, x=ref.x[:n], tau=ref.tau[:n], w=w_ref(ref.w_coeffs, t)
        )
    return _Track(params=ref.params, t=ref.t, x=ref.x, tau=ref.tau, w=jnp.zeros_like(ref.t))


def saturation_model(
    ref: Reference, u_max: float, model: str = "frozen", every: int = 32
) -> SaturationModel:
    """ū = min over the reference nodes of |α_ref(t)| (u_max − |τ_ref(t)|); docs/saturation.md §2.

    Args:
      ref: the reference step (nodes every T/n; the minimum is taken over all of them), or a
        :class:`jaxacro.gait.Gait` (its step's nodes; docs/saturation.md §10).
      u_max: torque limit [Nm]; must exceed max_t |τ_ref(t)| (else the reference itself
        saturates and no error is certifiable).
      model: "frozen" (the default, α and β at the reference) or "first_order" (the first-order
        change c(t) e of the pseudo-passive torque included, sampled at every ``every``-th node).
    Returns:
      :class:`SaturationModel`.
    Raises:
      InputError: u_max not a finite number above max |τ_ref|.
    """
    u = vd.number("u_max", u_max, positive=True, what="a positive finite torque limit [Nm]")
    vd.choice("model", model, ("frozen", "first_order"))
    every = vd.count("every", every)
    tr = _track(ref)
    alpha = np.asarray(_alphas(tr.params, tr.x))
    tau = np.asarray(tr.tau)
    tmax = float(np.max(np.abs(tau)))
    if not (np.isfinite(u) and u > tmax):
        raise InputError(
            f"u_max must exceed the reference's peak torque max|τ_ref| = {tmax:.4g} Nm, got {u_max}"
        )
    wl = np.abs(alpha) * (u - np.abs(tau))
    i = int(np.argmin(wl))
    t = np.asarray(tr.t)
    if model == "frozen":
        offsets, limits = np.zeros((1, 4)), np.array([wl[i]])
    elif model == "first_order":
        k = slice(None, None, max(1, int(every)))
        offsets = alpha[k, None] * torque_sensitivity(ref, every)
        limits = wl[k]
    else:
        raise InputError(f"model must be 'frozen' or 'first_order', got {model!r}")
    return SaturationModel(
        u_max=u,
        w_limit=float(wl[i]),
        t_worst=float(t[i]),
        t=t,
        alpha_ref=alpha,
        tau_ref=tau,
        model=model,
        offsets=offsets,
        limits=limits,
    )


def initial_error_map(ref: Reference) -> np.ndarray:
    """J (4, 2) with e(0) = ξ(x(0)) − ξ_ref(0) = J δ for x(0) = (q_ref(0), dq_ref(0)·(1 + δ)).

    ξ1, ξ3 depend on q only, and (ξ2, ξ4) = Φ2(q) dq (docs/saturation.md §3), so e(0) is exactly
    linear in δ: rows 2 and 4 of J are Φ2(q_ref(0)) diag(dq_ref(0)), rows 1 and 3 are zero.
    ``ref``: the reference step or a :class:`jaxacro.gait.Gait` (x_ref(0) its post-impact state).
    """
    tr = _track(ref)
    x0 = np.asarray(tr.x[0], dtype=np.float64)
    m = np.asarray(coords.phi2(tr.params, jnp.asarray(x0[:2])))
    J = np.zeros((4, 2))
    J[1] = m[0] * x0[2:]
    J[3] = m[1] * x0[2:]
    return J


def torque_sensitivity(ref: Reference, every: int = 16) -> np.ndarray:
    """c(t) = ∂τ_pp/∂e at the reference, τ_pp(x) = −β(x)/α(x): the first-order change of the
    pseudo-passive torque with the error, which the saturation model neglects (α, β frozen at
    x_ref; docs/saturation.md §2). c = (∂ξ/∂x)⁻ᵀ ∇_x τ_pp at every ``every``-th reference node.
    On a :class:`jaxacro.gait.Gait`, τ_pp(x) = (w_ref(t) − β(x))/α(x) (docs/saturation.md §10).

    Returns:
      c, shape (n, 4) [Nm per unit of e].
    """
    tr = _track(ref)
    k = slice(None, None, max(1, int(every)))
    if isinstance(ref, Gait):
        return np.asarray(_sensitivities_w(tr.params, tr.x[k], tr.w[k]))
    return np.asarray(_sensitivities(tr.params, tr.x[k]))


def _xi_solve(p, x, grad):
    """(∂ξ/∂x)⁻ᵀ grad: a gradient in x as a gradient in e."""
    jx = jax.jacfwd(lambda y: coords.to_xi(p, y))(x)
    return jnp.linalg.solve(jx.T, grad)


@jax.jit
def _sensitivities_w(p, xs, ws):
    def one(x, w):
        return _xi_solve(p, x, jax.grad(lambda y: reference_torque_of(p, y, w))(x))

    return jax.vmap(one)(xs, ws)


@jax.jit
def _sensitivities(p: Params, xs):
    def one(x):
        return _xi_solve(p, x, jax.grad(lambda y: pseudo_passive_torque(p, y))(x))

    return jax.vmap(one)(xs)


def neglected_torque(P, c) -> float:
    """max over t and over E = {eᵀPe ≤ 1} of |c(t) e| = max_t sqrt(c(t) P⁻¹ c(t)ᵀ) [Nm]: the
    largest first-order torque change on E that the frozen-α, β model leaves out."""
    t, Pt = _unit_diag(_pd("P", P))
    c = np.asarray(vd.batch("c", c, 4))
    L = np.linalg.cholesky(Pt)
    z = np.linalg.solve(L, (np.asarray(c) * t[None]).T)
    return float(np.max(np.linalg.norm(z, axis=0)))


# ----------------------------------------------------------------------------------------------
# Input checks


def _gain(K) -> np.ndarray:
    if np.shape(K) == (1, 4) and not isinstance(K, str):
        K = np.asarray(K)[0]  # a row gain
    return np.asarray(vd.vector("K", K, 4, what="4 finite numbers (u = K e)"))


def _vertices(vertices, name="vertices") -> np.ndarray:
    what = "a finite (m, 3) array of (μ1, μ2, μ3)"
    v = np.asarray(vd.array(name, vertices, what=what))
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise InputError(f"{name} must be {what}, got {vd.show(vertices)}")
    return v


def _jmap(J) -> np.ndarray:
    what = "a finite rank-2 (4, 2) matrix"
    j = np.asarray(vd.array("J", J, (4, 2), what=what))
    if np.linalg.matrix_rank(j) < 2:
        raise InputError(f"J must be {what}, got {vd.show(J)}")
    return j


def _rate(rate) -> float:
    return vd.number("the decay rate", rate, nonneg=True)


def _sat(sat) -> SaturationModel:
    return vd.instance("sat", sat, SaturationModel, "a SaturationModel (see saturation_model)")


def _pd(name: str, P) -> np.ndarray:
    """A symmetric positive definite 4×4 matrix (an ellipsoid's P), InputError otherwise."""
    return np.asarray(vd.matrix(name, P, 4, symmetric_pd=True))


def _radius(radius) -> float:
    return vd.number("radius", radius, positive=True)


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

    @property
    def status(self) -> Status:
        """:class:`Status` ``CERTIFIED`` or ``CHECK_FAILED`` (no solver is involved)."""
        return Status.CERTIFIED if self.certified else Status.CHECK_FAILED

    def require(self) -> Check:
        """Return self if certified, else raise :class:`LMISolverError` (check_failed)."""
        detail = f"(rate {self.rate_vertices:.3g}, inclusion {self.inclusion:.6f}, corners "
        self.status.raise_for("satcert.check", detail + f"{self.corners:.6f})")
        return self


def _unit_diag(P):
    """(t, P̃) with P̃ = diag(t) P diag(t) of unit diagonal (t = 1/sqrt(diag P))."""
    t = 1.0 / np.sqrt(np.abs(np.diag(P)))
    Pt = P * np.outer(t, t)
    return t, 0.5 * (Pt + Pt.T)


def _decay_rates(P, Acl, G=None, T=None) -> np.ndarray:
    """Achieved decay rate of each closed-loop matrix (see :class:`Check`), in the unit-diagonal
    basis of P (a congruence: Sylvester's law keeps the signs, and the eigenvalues are accurate
    although P spans decades)."""
    t, Pt = _unit_diag(P)
    At = Acl * (t[None, :] / t[:, None])[None]  # diag(t)⁻¹ Acl diag(t)
    Mt = np.swapaxes(At, -1, -2) @ Pt + Pt @ At
    if G is not None:
        z = t * (P @ B_ERR[:, 0] - G * T)  # diag(t)(PB − GᵀT)
        Mt = Mt + np.outer(z, z)[None] / (2.0 * T)
    return -whitened_max_eig(Mt, Pt)


def box_radius(P, J) -> float:
    """Largest r with J·[−r, r]² ⊂ {eᵀPe ≤ 1}: 1 / max over the corners c of sqrt((Jc)ᵀP(Jc))."""
    Pd = delta_section(P, J)
    q = np.einsum("ci,ij,cj->c", _CORNERS, Pd, _CORNERS)
    return float(1.0 / np.sqrt(np.max(q)))


def delta_section(P, J) -> np.ndarray:
    """P_δ = JᵀPJ (2, 2): the δ with J δ ∈ E form the ellipse δᵀP_δδ ≤ 1 (E's section)."""
    P = _pd("P", P)
    J = _jmap(J)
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
    K = _gain(K)
    J = _jmap(J)
    sat = _sat(sat)
    rate = _rate(rate)
    P = np.asarray(vd.matrix("P", P, 4))
    radius = vd.number("radius", radius, nonneg=True)
    P = 0.5 * (P + P.T)
    sector = G is not None
    if sector:
        G = _gain(G)
        T = vd.number("T", T)
    sets = [_vertices(vertices)]
    if samples is not None:
        sets.append(_vertices(samples, "samples"))
    t, Pt = _unit_diag(P)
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
    rates = [
        float(np.min(_decay_rates(P, error_matrices(s) + B_ERR @ K[None], G, T))) for s in sets
    ]
    h = K[None] + sat.offsets - (G[None] if sector else 0.0)  # (n_k, 4)
    Lp = np.linalg.cholesky(Pt)
    inc = float(np.max(np.linalg.norm(np.linalg.solve(Lp, (h * t).T), axis=0) / sat.limits))
    cor = float(radius) ** 2 * float(
        np.max(np.einsum("ci,ij,cj->c", _CORNERS, J.T @ P @ J, _CORNERS))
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
        if not self.certified:
            self.status.raise_for(f"{self.kind} certificate", self.message)
        return self


def _outcome(status: Status) -> str:
    """A certificate's status when nothing passed the numpy check: the solver said infeasible,
    or it returned a point that failed the check, or it failed."""
    if status is Status.INFEASIBLE:
        return "infeasible"
    return "check_failed" if status.ok else "solver_error"


def _neg(M, eps):
    """M ⪯ −eps·I for a (symmetric) cvxpy block, symmetrised explicitly (eps a Parameter)."""
    return 0.5 * (M + M.T) << -eps * np.eye(M.shape[0])


class _SDP(NamedTuple):
    """A compiled scaled SDP (DPP: new data only set Parameters, nothing is recompiled)."""

    problem: cp.Problem
    par: dict
    var: dict


@functools.lru_cache(maxsize=16)
def _sdp(m: int, kind: str, synth: bool, nk: int, impact: bool = False) -> _SDP:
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
            cons.append(_neg(cp.bmat([[top, off], [off.T, corner]]), par["eps"]))
        else:
            cons.append(_neg(top, par["eps"]))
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
    return _SDP(prob, par, var)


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
    p["eps"].value = EPS_LMI * max(1.0, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))
    p["v"].value = Di @ (J @ _CORNERS.T)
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


def _start_scaling(A_all, K, ub, rate) -> np.ndarray:
    """d = sqrt(diag Q0): Q0 solves (A + BK + rate/2)Q0 + Q0(·)ᵀ = −I at the mean vertex (for
    the synthesis K is the LQR gain there), scaled so that K Q0 Kᵀ = ū² (E touches the region)."""
    A0 = A_all.mean(axis=0)
    if K is None:
        K, _ = lqr(A0)
    Acl = A0 + B_ERR @ K[None] + 0.5 * rate * np.eye(4)
    try:
        Q0 = sla.solve_continuous_lyapunov(Acl, -np.eye(4))
        if not (np.all(np.isfinite(Q0)) and np.min(np.linalg.eigvalsh(Q0)) > 0):
            raise np.linalg.LinAlgError("not positive definite")
    except (ValueError, np.linalg.LinAlgError):
        Q0 = np.eye(4)
    kq = float(K @ Q0 @ K)
    c = ub / np.sqrt(kq) if kq > 0 else 1.0
    return np.sqrt(np.diag(Q0)) * c


def _run(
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
    K = None if K is None else _gain(K)
    V = _vertices(vertices)
    J = _jmap(J)
    sat = _sat(sat)
    rate = _rate(rate)
    if samples is not None:
        samples = _vertices(samples, "samples")
    if not (isinstance(max_passes, int) and max_passes >= 1):
        raise InputError(f"max_passes must be a positive integer, got {max_passes!r}")
    A_all = error_matrices(V)
    ub = sat.w_limit
    d = _start_scaling(A_all, K, ub, rate)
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
    if best is None:
        # the solver returned a point that the numpy check refused, or said infeasible, or failed
        st = Status.CHECK_FAILED if status.ok else Status.of_outcome(status)
        if st is Status.INFEASIBLE:
            msg = f"no ellipsoid satisfies the {kind} conditions at rate {rate:g}/s {msg}"
        elif not msg:
            msg = f"CLARABEL status {status!r}"
        return EllipsoidCertificate(
            kind=kind,
            status=st,
            K=Kout,
            P=None,
            rate=rate,
            radius=0.0,
            G=None,
            T=None,
            u_max=sat.u_max,
            w_limit=ub,
            P_delta=None,
            check=None,
            n_vertices=V.shape[0],
            n_passes=n,
            solve_s=elapsed,
            message=msg,
            model=sat.model,
        )
    P, radius, Kn, G, T, chk = best
    return EllipsoidCertificate(
        kind=kind,
        status=Status.CERTIFIED,
        K=Kn,
        P=P,
        rate=rate,
        radius=float(radius),
        G=G,
        T=T,
        u_max=sat.u_max,
        w_limit=ub,
        P_delta=delta_section(P, J),
        check=chk,
        n_vertices=V.shape[0],
        n_passes=n,
        solve_s=elapsed,
        message="",
        model=sat.model,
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
    return _run("linear", K, vertices, J, sat, rate, samples, max_passes, solver_opts)


def certify_sector(K, vertices, J, sat: SaturationModel, rate=DEFAULT_RATE, **options):
    """The largest δ-box certified with saturation allowed on E, by the generalised sector
    condition (Gomes da Silva & Tarbouriech 2005; docs/saturation.md §4, (b)).

    maximise r  s.t.  [[(A_i+BK)Q + Q(A_i+BK)ᵀ + rate·Q, Wᵀ − BS], [W − SBᵀ, −2S]] ≺ 0 ∀ i,
                      [[Q, (KQ − W)ᵀ], [KQ − W, ū²]] ⪰ 0,  the corner LMIs;
    with P = Q⁻¹, G = W Q⁻¹ and the multiplier T = S⁻¹. Args (``options``: samples,
    max_passes, solver_opts) and Returns as :func:`certify_linear`.
    """
    return _run("sector", K, vertices, J, sat, rate, **options)


def design(vertices, J, sat: SaturationModel, rate=DEFAULT_RATE, kind="sector", **options):
    """Saturation-aware synthesis: the gain of largest certified δ-box (docs/saturation.md §6).

    The LMIs of :func:`certify_sector` (or :func:`certify_linear`) with Y = KQ as a further
    variable, jointly convex in (Q, Y, W, S, r): A_iQ + BY + (·)ᵀ replaces (A_i + BK)Q + (·)ᵀ and
    Y − W (or Y) the inclusion row; K = Y Q⁻¹. Returns the :class:`EllipsoidCertificate` of the
    design itself (K in ``.K``); re-certify K with :func:`certify_sector` on another polytope.
    ``options``: samples, max_passes, solver_opts as :func:`certify_linear`.
    """
    return _run(kind, None, vertices, J, sat, rate, **options)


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


def _starts(P_delta, radius, n, seed, boundary_fraction) -> np.ndarray:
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
    delta = _starts(cert.P_delta, r, n, seed, boundary_fraction)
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
    V = _vertices(vertices)
    J = _jmap(J)
    sat = _sat(sat)
    rate = _rate(rate)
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
        eps = EPS_LMI * max(1.0, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))
        cons = [sh >= 0]
        for Ai in At:
            C = Ai @ Qt + (r / d[3]) * (e4 @ Yh)
            top = C + C.T + rate * Qt
            off = wh.T - sh * e4
            corner = cp.reshape(-2.0 * (d[3] / ub) * sh, (1, 1), order="C")
            cons.append(_neg(cp.bmat([[top, off], [off.T, corner]]), eps))
        one = np.array([[1.0 - EPS_BOUND]])
        sk = ub / np.asarray(sat.limits)
        for k in range(sat.offsets.shape[0]):
            h = sk[k] * ((r / ub) * Yh - wh) + ((sk[k] * sat.offsets[k] * d / ub)[None]) @ Qt
            cons.append(cp.bmat([[Qt, h.T], [h, one]]) >> 0)
        for c in _CORNERS:
            v = (region * (J @ c) / d)[:, None]
            cons.append(cp.bmat([[one, v.T], [v, Qt]]) >> 0)
        return cons

    return extra


# ----------------------------------------------------------------------------------------------
# Walking: certified errors across the impact (docs/saturation.md §10)

STEP_LAMBDA = 0.9  # default contraction of √V per step that the step-map certificate states
WALK_TOL = 1e-3  # a walk converges when ‖x⁺_N − x_ref(0)‖₂ ≤ WALK_TOL · ‖x⁺_0 − x_ref(0)‖₂
GROWTH_RTOL = 0.02  # relative bracket of the bisection on the impact growth γ
GROWTH_MAX = 1e4  # the bisection on γ gives up above it ("at least GROWTH_MAX")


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
    return np.asarray(_transitions(g, jnp.asarray(_gain(K), dtype=g.x0.dtype)))


def impact_growth(P, Xi) -> float:
    """λmax(ΞᵀPΞ, P): the largest factor by which the impact Ξ multiplies V = eᵀPe."""
    t, Pt = _unit_diag(_pd("P", P))
    Xi = np.asarray(vd.matrix("Xi", Xi, 4))
    Xt = np.asarray(Xi) * (t[None, :] / t[:, None])  # diag(t)⁻¹ Ξ diag(t)
    return float(whitened_max_eig(Xt.T @ Pt @ Xt, Pt))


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
    sat = saturation_model(g, u_max)
    c = torque_sensitivity(g, every=1)
    limits = np.abs(sat.alpha_ref) * (sat.u_max - np.abs(sat.tau_ref))
    return WalkingModel(
        float(g.T),
        initial_error_map(g),
        impact_jacobian(g),
        sat.t,
        sat.alpha_ref,
        sat.tau_ref,
        c,
        limits,
        sat.u_max,
        sat,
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
        cons.append(_neg(C + C.T + par["rate"] * Qt, par["eps"]))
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
    sdp.par["eps"].value = EPS_LMI * max(1.0, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))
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
    K, V = _gain(K), _vertices(vertices)
    iters = vd.count("iters", iters)
    A_all = error_matrices(V)
    Acl = A_all + B_ERR @ K[None]
    hi = -2.0 * float(np.max(np.real(np.linalg.eigvals(Acl))))
    if not hi > 0:
        return 0.0
    d = _start_scaling(A_all, K, 1.0, 0.0)
    lo = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        P = _gevp_feasible(Acl, d, mid, solver_opts=solver_opts)
        if P is not None and np.min(_decay_rates(P, Acl)) > mid:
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
    K, V = _gain(K), _vertices(vertices)
    Xi = np.asarray(vd.matrix("Xi", Xi, 4))
    rate = _rate(rate)
    A_all = error_matrices(V)
    Acl = A_all + B_ERR @ K[None]
    d = _start_scaling(A_all, K, 1.0, rate)
    lo = max(float(np.max(np.abs(np.linalg.eigvals(Xi)))) ** 2, 1e-12)  # γ ≥ ρ(Ξ)²
    hi, best = GROWTH_MAX, None
    P = _gevp_feasible(Acl, d, rate, Xi, hi, solver_opts)
    if P is None or not np.min(_decay_rates(P, Acl)) > rate:
        return np.inf, None
    best = (impact_growth(P, Xi), P)
    hi = min(hi, best[0])
    while hi > lo * (1 + GROWTH_RTOL):
        mid = np.sqrt(lo * hi)
        P = _gevp_feasible(Acl, d, rate, Xi, mid, solver_opts)
        if P is not None and np.min(_decay_rates(P, Acl)) > rate:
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

    status: str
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
    K, V = _gain(K), _vertices(vertices)
    r_max = float("nan")
    if rates is None:
        r_max = max_common_rate(K, V, solver_opts=solver_opts)
        rates = tuple(r_max * f for f in (0.0, 0.25, 0.5, 0.75, 0.95))
    rates = tuple(_rate(r) for r in rates)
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
        c = _run(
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
            "infeasible",
            False,
            kind,
            None,
            float(best[1]),
            0.0,
            None,
            growth,
            float(best[0]),
            float(best[0]),
            float(best[1]),
            r_max,
            rates,
            None,
            msg,
        )
    growth = impact_growth(cert.P, wm.Xi)
    return AcrossImpact(
        "certified",
        True,
        kind,
        cert.P,
        cert.rate,
        cert.radius,
        cert.P_delta,
        growth,
        growth * float(np.exp(-cert.rate * wm.T)),
        float(best[0]),
        float(best[1]),
        r_max,
        rates,
        cert,
        "",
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


class StepMapCertificate(NamedTuple):
    """A first-order certificate of the step map (docs/saturation.md §10, (2)).

    Fields: status ("certified", "infeasible", "solver_error", "check_failed"); P (4, 4) or None;
    lam: the stated contraction of √V per step; radius: the δ-box radius (0 unless certified);
    M (4, 4) = Ξ Φ(T, 0); rho: its spectral radius; P_delta (2, 2) or None; check:
    :class:`StepMapCheck` or None; n_rows: torque rows in the SDP; solve_s; message.
    """

    status: str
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

    @property
    def certified(self) -> bool:
        return self.status == "certified"


def step_rows(K, Phis, wm: WalkingModel) -> np.ndarray:
    """v_k = (K + α_ref(t_k) c(t_k)) Φ(t_k, 0) / ū(t_k), shape (n+1, 4): the torque stays
    unsaturated at t_k, to first order, iff |v_k e(0)| ≤ 1."""
    vd.instance("wm", wm, WalkingModel, "a WalkingModel (see walking_model)")
    Phis = np.asarray(vd.array("Phis", Phis))
    if Phis.ndim != 3 or Phis.shape[1:] != (4, 4) or Phis.shape[0] != wm.c.shape[0]:
        raise InputError(f"Phis must have shape ({wm.c.shape[0]}, 4, 4), got {vd.show(Phis)}")
    h = _gain(K)[None] + wm.alpha[:, None] * wm.c
    return np.einsum("ki,kij->kj", h, Phis) / wm.limits[:, None]


def check_step_map(P, M, rows, J, lam: float, radius: float) -> StepMapCheck:
    """Re-check a step-map certificate with numpy: P ≻ 0, √λmax(MᵀPM, P) ≤ lam < 1,
    rows_k P⁻¹ rows_kᵀ ≤ 1 at every node (rows from :func:`step_rows`), r²(Jc)ᵀP(Jc) ≤ 1."""
    P = np.asarray(vd.matrix("P", P, 4, finite=False))
    M, J = np.asarray(vd.matrix("M", M, 4)), _jmap(J)
    rows = np.asarray(vd.batch("rows", rows, 4))
    lam = vd.number("lam", lam, lo=0.0, hi=1.0, open_lo=True, open_hi=True)
    radius = vd.number("radius", radius, nonneg=True)
    if not np.all(np.isfinite(P)):
        return StepMapCheck(False, -np.inf, np.inf, np.inf, np.inf)
    P = 0.5 * (P + P.T)
    t, Pt = _unit_diag(P)
    p_min = float(np.min(np.linalg.eigvalsh(Pt))) if np.all(np.diag(P) > 0) else -np.inf
    if not p_min > 0:
        return StepMapCheck(False, p_min, np.inf, np.inf, np.inf)
    lam_a = float(np.sqrt(max(impact_growth(P, M), 0.0)))
    Lp = np.linalg.cholesky(Pt)
    tq = float(np.max(np.linalg.norm(np.linalg.solve(Lp, (np.asarray(rows) * t).T), axis=0)))
    cor = float(radius) ** 2 * float(
        np.max(np.einsum("ci,ij,cj->c", _CORNERS, J.T @ P @ J, _CORNERS))
    )
    ok = lam_a <= lam < 1 and tq <= 1.0 and cor <= 1.0 and radius >= 0
    return StepMapCheck(bool(ok), p_min, lam_a, tq, cor)


@functools.lru_cache(maxsize=8)
def _step_sdp(nk: int) -> _SDP:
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
    return _SDP(cp.Problem(cp.Maximize(r), cons), par, {"Qt": Qt, "r": r})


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
    K = _gain(K)
    lam = vd.number("the step contraction λ", lam, lo=0.0, hi=1.0, open_lo=True, open_hi=True)
    every, max_passes = vd.count("every", every), vd.count("max_passes", max_passes)
    Phis = step_transitions(g, K)
    M = wm.Xi @ Phis[-1]
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    rows = step_rows(K, Phis, wm)
    sub = rows[::every]
    if not rho < lam:  # an eigenvector w of Mᵀ gives |z|² w*Qw ≤ λ² w*Qw: no Q can exist
        msg = f"λ = {lam:g} is not above ρ(M) = {rho:.6g}: no Q ≻ 0 has MQMᵀ ⪯ λ²Q"
        elapsed = time.perf_counter() - t0
        return StepMapCertificate(
            "infeasible", None, lam, 0.0, M, rho, None, None, sub.shape[0], elapsed, msg
        )
    sdp = _step_sdp(sub.shape[0])
    try:
        Q0 = sla.solve_discrete_lyapunov(M / lam, np.eye(4))
        if not (np.all(np.isfinite(Q0)) and np.min(np.linalg.eigvalsh(Q0)) > 0):
            raise np.linalg.LinAlgError("not positive definite")
    except (ValueError, np.linalg.LinAlgError):
        Q0 = np.eye(4)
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
        p["v"].value = Di @ (wm.J @ _CORNERS.T)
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
        st = _outcome(status)
        if st == "infeasible":
            msg = (
                f"no Q has M Q Mᵀ ⪯ λ²Q with the torque rows (λ = {lam:g}, ρ(M) = {rho:.4g}) {msg}"
            )
        return StepMapCertificate(
            st, None, lam, 0.0, M, rho, None, None, sub.shape[0], elapsed, msg
        )
    P, radius, chk = best
    return StepMapCertificate(
        "certified",
        P,
        lam,
        float(radius),
        M,
        rho,
        delta_section(P, wm.J),
        chk,
        sub.shape[0],
        elapsed,
        "",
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
    radius = _radius(radius)
    u_max = vd.number("u_max", u_max, positive=True)
    K = _gain(K)
    P = _pd("P", P)
    J = initial_error_map(g)
    delta = _starts(delta_section(P, J), radius, n, seed, boundary_fraction)
    x0 = np.asarray(g.x0)
    x0s = np.concatenate([np.broadcast_to(x0[:2], delta.shape), x0[2:] * (1 + delta)], axis=1)
    cfg = wk.WalkConfig(n_per_step=int(n_per_step), max_steps=int(steps), step_min=step_min)
    res = wk.walk_batch(g, jnp.asarray(K), jnp.asarray(x0s), float(u_max), cfg)
    xp = np.asarray(res.x_plus)  # (n, N+1, 4)
    err = np.linalg.norm(xp - x0, axis=-1)
    flags = np.stack([np.asarray(f) for f in res.flags], axis=1)  # (n, 5)
    flagged = np.any(flags >= 0, axis=1)
    survived = np.asarray(res.steps_survived)
    ratio = err[:, -1] / err[:, 0]
    success = (survived == steps) & ~flagged & (ratio <= WALK_TOL)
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
        int(delta.shape[0]),
        float(np.mean(success)),
        int(steps),
        delta,
        success,
        flagged,
        survived,
        ratio,
        saturated,
        np.max(V, axis=1),
        contraction,
        reasons,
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

    status: str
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

    @property
    def certified(self) -> bool:
        return self.status == "certified"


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
        np.max(np.einsum("ci,ij,cj->c", _CORNERS, J.T @ P[0] @ J, _CORNERS))
    )
    return decay, inc, impact, step, cor


@functools.lru_cache(maxsize=4)
def _scheduled_sdp(N: int) -> _SDP:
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
        Pdot = par["inv_dt"] * (Ps[j + 1] - Ps[j])
        for Pe in (Ps[j], Ps[j + 1]):
            for i in range(8):
                r0 = 4 * (8 * j + i)
                Ai = par["At"][r0 : r0 + 4, :]
                cons.append(_neg(Pdot + Ai.T @ Pe + Pe @ Ai, par["eps"]))
            corner = cp.reshape(par["ub2"][j], (1, 1), order="C")
            cons.append(cp.bmat([[Pe, kd.T], [kd, corner]]) >> 0)
    XP = Ps[0] @ par["Xt"]
    # ΞᵀP_0Ξ ⪯ (1 − ε')P_N (Schur, P_0 ≻ 0)
    cons.append(cp.bmat([[(1.0 - EPS_BOUND) * Ps[N], XP.T], [XP, Ps[0]]]) >> 0)
    cons.append(par["L"] @ cp.reshape(Ps[0], (16,), order="C") <= s)
    return _SDP(cp.Problem(cp.Minimize(s), cons), par, {"P": Ps, "s": s})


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
    K = _gain(K)
    Acl, ub = _segment_data(g, K, wm, segments)
    N = segments
    M = wm.Xi @ step_transitions(g, K)[-1]
    try:
        Q0 = sla.solve_discrete_lyapunov(M / STEP_LAMBDA, np.eye(4))
        d = np.sqrt(np.diag(Q0))
        if not np.all(np.isfinite(d) & (d > 0)):
            raise np.linalg.LinAlgError("not positive definite")
    except (ValueError, np.linalg.LinAlgError):
        d = np.ones(4)
    D, Di = np.diag(d), np.diag(1 / d)
    sdp = _scheduled_sdp(N)
    p = sdp.par
    At = np.einsum("ij,nmjk,kl->nmil", Di, Acl, D)  # (N, 8, 4, 4)
    p["At"].value = At.reshape(-1, 4)
    p["inv_dt"].value = N / wm.T
    p["ub2"].value = ub**2 * (1 - EPS_BOUND)
    p["kd"].value = (K * d)[None]
    p["Xt"].value = Di @ wm.Xi @ D
    v = Di @ (wm.J @ _CORNERS[:2].T)  # (4, 2)
    p["L"].value = np.einsum("ic,jc->cij", v, v).reshape(2, 16)
    p["eps"].value = EPS_LMI * max(1.0, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))
    prob, Ps, s = sdp.problem, sdp.var["P"], sdp.var["s"]
    status, msg = solve(prob, solver_opts)
    bad = (None, 0.0, None, np.nan, np.nan, np.nan, np.nan, N)
    if not status.ok or s.value is None:
        st = "infeasible" if status is Status.INFEASIBLE else "solver_error"
        return ScheduledCertificate(st, *bad, time.perf_counter() - t0, f"{st} {msg}")
    P = np.stack([Di @ (0.5 * (p.value + p.value.T)) @ Di for p in Ps])
    if not np.all(np.isfinite(P)) or not all(np.min(np.linalg.eigvalsh(D @ p @ D)) > 0 for p in P):
        return ScheduledCertificate("solver_error", *bad, time.perf_counter() - t0, "P not ≻ 0")
    radius = (1.0 - RADIUS_SHRINK) * box_radius(P[0], wm.J)
    decay, inc, imp, step, cor = check_scheduled(P, Acl, ub, K, M, wm.Xi, wm.J, wm.T, radius, d)
    ok = decay < 0 and inc <= 1 and imp <= 1 and step < 1 and cor <= 1
    msg = (
        ""
        if ok
        else f"numpy re-check failed (decay {decay:.3g}, inclusion {inc:.6f}, impact {imp:.6f})"
    )
    return ScheduledCertificate(
        "certified" if ok else "check_failed",
        P if ok else None,
        float(radius) if ok else 0.0,
        delta_section(P[0], wm.J) if ok else None,
        step,
        decay,
        inc,
        imp,
        N,
        time.perf_counter() - t0,
        msg,
    )
