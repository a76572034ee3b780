"""Gains designed for the walking cycle: a clock-scheduled Lyapunov function across the impact.

docs/cycle.md. The Table 1 gains are designed for one step of a linear system on a hull of
μ(t); this module designs the gain K (u = K e, constant on the step's clock, so that the walking
rollout runs it) for the periodic hybrid error system of the walker in ξ-error coordinates:

    ė = (A(μ(t)) + B K) e  on the step's clock t ∈ [0, T],      e⁺ = Ξ e(T)  at the impact,

(Ξ the saltation-corrected impact Jacobian, ``certify.impact_jacobian``). A clock-scheduled
V(t, e) = eᵀP(t)e, P linear on each of N segments [t_j, t_{j+1}] of the step (P_j at the ends),
certifies, to first order, that R = {eᵀP_0e ≤ 1} is mapped into λ²R by one step and impact with
the torque inside ±u_max on the way, when

    (D)  (P_{j+1} − P_j)/Δt + A_clᵀP + P A_cl ⪯ −εI     for P ∈ {P_j, P_{j+1}} and the 8 vertices
                                                        A_cl = A(μ_i) + BK of the box of μ(t)
                                                        over segment j;
    (U)  [[P(t_k), h_kᵀ], [h_k, ū_k²]] ⪰ 0               at every node t_k of the gait's grid,
                                                        h_k = K + α_ref(t_k) c(t_k),
                                                        ū_k = |α_ref(t_k)|(u_max − |τ_ref(t_k)|);
    (J)  [[λ²P_N, ΞᵀP_0], [P_0Ξ, P_0]] ⪰ 0               (⇔ ΞᵀP_0Ξ ⪯ λ²P_N);

and the δ-box |δ|∞ ≤ r lies in R when r²(Jc)ᵀP_0(Jc) ≤ 1 at its corners (e(0) = Jδ,
``satcert.initial_error_map``). (D) is affine in P for fixed A and in A for fixed P, so the
2 × 8 end–vertex pairs cover every t in the segment and every μ in its box: V is
non-increasing along the linearised loop; (U) is the first-order torque of SPEC §12 with the
c(t) term of the step-map certificate (``certify.step_rows``), checked at the nodes; (J) makes
the impact shrink V by λ².

Synthesis (:func:`build_cycle`). With K fixed, (D), (U), (J) are LMIs in (P_0 … P_N) (the
*P-step*: minimise s with (Jc)ᵀP_0(Jc) ≤ s, r = 1/√s). A constant K with a varying P is
bilinear (Y = KQ needs a common Q), so K is found by an outer search: Nelder–Mead on
K = K0 ⊙ exp(z) (relative changes of each entry, signs kept) maximising the P-step's certified
radius, from a registry design K0. (Alternating with a K-step at fixed P does not move: the
P-step's optimum leaves (U) and (D) active, so K0 is already optimal for its own P.) Every SDP
is solved by cvxpy + CLARABEL in a diagonally scaled basis P̃ = D P D, D = diag(d) fixed by the
start gain's discrete Lyapunov function, and nothing is called certified until
:func:`check_cycle` — numpy only — has re-checked P_j ≻ 0, every (D) eigenvalue, (U) at every
node, (J), the corners and the V factor λmax(MᵀP_0M, P_0) ≤ λ² of the return-map Jacobian
M = Ξ Φ(T, 0) of the gain (``certify.step_transitions``, integrated along μ(t) itself, not the
boxes).

What this is: a *first-order* certificate (SPEC §14): the error dynamics, the impact and the
touchdown timing (saltation) are linearised at the gait, the torque row is first order and
checked at the grid's nodes, μ(t) is enclosed by boxes of dense samples. It states nothing about
the real walker until a validated proof on the step map (issue 23, item 1) confirms it; the
probabilistic certificate and the falsification of :mod:`jaxacro.evidence` test it on the walker.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import cvxpy as cp
import numpy as np
import scipy.optimize as opt

from ..errordyn import B_ERR, error_matrices
from ..errors import InputError, Status, require_certified
from ..lmi import solve, whitened_max_eig
from ..satcert import box_radius, impact_growth, strict_margin
from . import poincare
from .certify import (
    STEP_LAMBDA,
    WalkingModel,
    segment_decay,
    step_scales,
    step_transitions,
    walking_model,
)
from .gait import Gait, mu_samples, step_index

__all__ = [
    "SEGMENTS",
    "DENSE",
    "EVALUATIONS",
    "SEARCH_STEP",
    "EPS_DECAY",
    "EPS_REL",
    "CycleProblem",
    "cycle_problem",
    "segment_vertices",
    "node_weights",
    "CycleCheck",
    "check_cycle",
    "CycleCertificate",
    "solve_p",
    "DESIGNS",
    "build_cycle",
    "state_metric",
]

SEGMENTS = 32  # segments N of the step's clock (P linear on each)
DENSE = 4  # μ(t) samples per grid node for the boxes of the segments
EVALUATIONS = 40  # P-steps of the gain search of build_cycle
# the gains designed for the cycle that the studies know by name (docs/cycle.md §7): name →
# (the registry design it starts from, P-steps of its gain search)
DESIGNS = {"cycle-h2-box": ("h2-box", 20)}
SEARCH_STEP = 0.3  # initial Nelder–Mead steps in log-gain (≈ 30% changes of each entry)
EPS_DECAY = 1e-7  # decay margin of (D), relative to max ‖Ã_cl‖ in the scaled basis
EPS_REL = 1e-6  # relative margin of (U) and (J) below their bounds
MARGINS = (1.0, 10.0, 100.0, 1000.0)  # margin factors tried until the numpy check passes
RADIUS_SHRINK = 1e-9  # the reported radius is (1 − RADIUS_SHRINK)·(largest radius for P_0)

_CORNERS = np.array([[1.0, 1.0], [1.0, -1.0]])  # E symmetric: two δ-box corners suffice


class CycleProblem(NamedTuple):
    """The data of the cycle LMIs for a gait at a torque limit (gain-free).

    Fields: wm: :class:`certify.WalkingModel` (J, Ξ, nodes t_k, α_ref, τ_ref, c, ū_k, u_max);
    N: segments; A (N, 8, 4, 4): the open-loop A(μ) at the 8 vertices of each segment's μ-box;
    W (n+1, N+1): node weights, P(t_k) = Σ_j W[k, j] P_j; lam: the stated λ (√V factor per step).
    """

    wm: WalkingModel
    N: int
    A: np.ndarray
    W: np.ndarray
    lam: float


def segment_vertices(g: Gait, segments: int = SEGMENTS, dense: int = DENSE) -> np.ndarray:
    """A(μ) at the 8 corners of the box of μ(t) over each segment [jT/N, (j+1)T/N], from
    dense × n + 1 samples of μ(t) on [0, T] (both ends included), shape (N, 8, 4, 4)."""
    n = step_index(g)
    if not (isinstance(segments, (int, np.integer)) and segments >= 1 and n % segments == 0):
        raise InputError(f"segments must divide the gait's {n} grid steps, got {segments!r}")
    _, mu = mu_samples(g, dense * n + 1)
    per = dense * n // segments
    seg = [mu[j * per : (j + 1) * per + 1] for j in range(segments)]
    lo = np.stack([s.min(axis=0) for s in seg])
    hi = np.stack([s.max(axis=0) for s in seg])
    pick = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])  # (8, 3)
    corners = np.where(pick[None] == 0, lo[:, None, :], hi[:, None, :])  # (N, 8, 3)
    return error_matrices(corners)


def node_weights(n: int, segments: int) -> np.ndarray:
    """W (n+1, N+1): the weights of the piecewise-linear P at the nodes t_k = kT/n,
    P(t_k) = Σ_j W[k, j] P_j (two non-zero entries per row)."""
    s = np.arange(n + 1) * segments / n
    j = np.minimum(np.floor(s).astype(int), segments - 1)
    w = s - j
    W = np.zeros((n + 1, segments + 1))
    W[np.arange(n + 1), j] = 1 - w
    W[np.arange(n + 1), j + 1] += w
    return W


def cycle_problem(
    g: Gait, u_max: float, segments: int = SEGMENTS, lam: float = STEP_LAMBDA, dense: int = DENSE
) -> CycleProblem:
    """The :class:`CycleProblem` of gait g at ±u_max (InputError for λ outside (0, 1))."""
    if not (0 < float(lam) < 1):
        raise InputError(f"lam must be in (0, 1) (the √V factor per step), got {lam!r}")
    wm = walking_model(g, u_max)
    A = segment_vertices(g, segments, dense)
    W = node_weights(step_index(g), segments)
    return CycleProblem(wm=wm, N=int(segments), A=A, W=W, lam=float(lam))


def state_metric(g: Gait, P) -> np.ndarray:
    """P_x = DTᵀ P DT (4, 4): the ellipsoid {eᵀPe ≤ 1} of ξ-errors as one of post-impact state
    errors e_x = x⁺ − x_ref(0), to first order (e = DT e_x, DT = ∂ξ/∂x at x_ref(0))."""
    DT = np.asarray(poincare.xi_jacobian(g, g.x0))
    Px = DT.T @ np.asarray(P, dtype=np.float64) @ DT
    return 0.5 * (Px + Px.T)


# --- the numpy check ---------------------------------------------------------------------------


class CycleCheck(NamedTuple):
    """The numpy re-check of the cycle LMIs (no solver), in the scaled basis of the solve.

    Fields: certified (all below hold); p_min: min_j λmin(P̃_j) (> 0); decay: max over segments,
    vertices and ends of λmax of (D) (< 0); torque: max_k h_k P(t_k)⁻¹ h_kᵀ / ū_k² (≤ 1);
    impact: λmax(ΞᵀP_0Ξ, P_N) (≤ λ²); step_factor: λmax(MᵀP_0M, P_0) of the return-map
    Jacobian (≤ λ²); corners: r² max_c (Jc)ᵀP_0(Jc) (≤ 1); lam: the stated λ.
    """

    certified: bool
    p_min: float
    decay: float
    torque: float
    impact: float
    step_factor: float
    corners: float
    lam: float

    @classmethod
    def failed(cls, p_min: float, lam: float) -> CycleCheck:
        """The check of a P that is no metric (non-finite, wrong shape or p_min ≤ 0): not
        certified, every other measure +inf."""
        inf = np.inf
        return cls(certified=False, p_min=p_min, decay=inf, torque=inf, impact=inf,
                   step_factor=inf, corners=inf, lam=lam)  # fmt: skip


def _rows(K, wm: WalkingModel) -> np.ndarray:
    """h_k = K + α_ref(t_k) c(t_k), (n+1, 4): the first-order torque row at the nodes (in w
    units; τ − τ_ref ≈ h_k e / α_ref)."""
    return np.asarray(K, dtype=np.float64)[None] + wm.alpha[:, None] * wm.c


def check_cycle(P, K, prob: CycleProblem, M, radius: float, d=None) -> CycleCheck:
    """Re-check the cycle certificate with numpy eigenvalues (docs/cycle.md §2).

    Args:
      P: (N+1, 4, 4) the P_j; K: (4,); prob: :class:`CycleProblem`; M: (4, 4) the return-map
      Jacobian Ξ Φ(T, 0) of K; radius: the claimed δ-box radius; d: (4,) the diagonal basis
      (P̃ = DPD; default: unit diagonal of P_0).
    Returns:
      :class:`CycleCheck`.
    """
    P = np.asarray(P, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    N, wm = prob.N, prob.wm
    if P.shape != (N + 1, 4, 4) or not np.all(np.isfinite(P)):
        return CycleCheck.failed(-np.inf, prob.lam)
    d = 1.0 / np.sqrt(np.abs(np.diag(P[0]))) if d is None else np.asarray(d, dtype=np.float64)
    D, Di = np.diag(d), np.diag(1.0 / d)
    Pt = D @ (0.5 * (P + np.swapaxes(P, -1, -2))) @ D
    p_min = float(np.min(np.linalg.eigvalsh(Pt)))
    if not p_min > 0:
        return CycleCheck.failed(p_min, prob.lam)
    Acl = Di @ (prob.A + B_ERR @ K[None]) @ D  # (N, 8, 4, 4)
    dt = wm.T / N
    decay = -np.inf
    for j in range(N):
        Pdot = (Pt[j + 1] - Pt[j]) / dt
        for Pe in (Pt[j], Pt[j + 1]):
            X = Pdot + np.swapaxes(Acl[j], -1, -2) @ Pe + Pe @ Acl[j]
            X = 0.5 * (X + np.swapaxes(X, -1, -2))
            decay = max(decay, float(np.max(np.linalg.eigvalsh(X))))
    h = _rows(K, wm) * d[None]  # h D
    Pk = np.einsum("kj,jab->kab", prob.W, Pt)
    quad = np.einsum("ka,ka->k", h, np.linalg.solve(Pk, h[..., None])[..., 0])
    Xt = Di @ wm.Xi @ D
    c = CycleCheck(
        certified=False,
        p_min=p_min,
        decay=decay,
        torque=float(np.max(quad / wm.limits**2)),
        impact=float(whitened_max_eig(Xt.T @ Pt[0] @ Xt, Pt[N])),
        step_factor=impact_growth(P[0], M),
        corners=float(radius) ** 2
        * float(np.max(np.einsum("ci,ij,cj->c", _CORNERS, wm.J.T @ P[0] @ wm.J, _CORNERS))),
        lam=prob.lam,
    )
    lam2 = prob.lam**2
    ok = c.decay < 0 and c.torque <= 1 and c.impact <= lam2 and c.step_factor <= lam2
    return c._replace(certified=bool(ok and c.corners <= 1))


# --- the two SDPs ------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _p_sdp(N: int, n: int):
    """The P-step SDP in the scaled basis (DPP): At (N·8·4, 4) the scaled closed-loop vertex
    matrices, inv_dt = N/T, H (n+1, 4) the scaled torque rows, ub2 (n+1,) = ū_k²(1 − ε'),
    Xt = D⁻¹ΞD, lam2 = λ²(1 − ε'), L (2, 16) corner rows, eps the decay margin."""
    par = {
        "At": cp.Parameter((N * 8 * 4, 4), name="At"),
        "inv_dt": cp.Parameter(nonneg=True, name="inv_dt"),
        "H": cp.Parameter((n + 1, 4), name="H"),
        "ub2": cp.Parameter(n + 1, nonneg=True, name="ub2"),
        "Xt": cp.Parameter((4, 4), name="Xt"),
        "lam2": cp.Parameter(nonneg=True, name="lam2"),
        "L": cp.Parameter((2, 16), name="L"),
        "eps": cp.Parameter(nonneg=True, name="eps"),
    }
    Ps = [cp.Variable((4, 4), symmetric=True, name=f"P{j}") for j in range(N + 1)]
    s = cp.Variable(name="s")
    cons = [P >> 0 for P in Ps]
    for j in range(N):
        for Pe in (Ps[j], Ps[j + 1]):
            cons += segment_decay(par, Ps, j, Pe)
    W = node_weights(n, N)
    for k in range(n + 1):
        j = np.flatnonzero(W[k])
        Pk = sum(W[k, i] * Ps[i] for i in j)
        hk = par["H"][k : k + 1, :]
        ub = cp.reshape(par["ub2"][k], (1, 1), order="C")
        cons.append(cp.bmat([[Pk, hk.T], [hk, ub]]) >> 0)
    XP = Ps[0] @ par["Xt"]
    cons.append(cp.bmat([[par["lam2"] * Ps[N], XP.T], [XP, Ps[0]]]) >> 0)
    cons.append(par["L"] @ cp.reshape(Ps[0], (16,), order="C") <= s)
    return cp.Problem(cp.Minimize(s), cons), par, Ps, s


def solve_p(K, prob: CycleProblem, d, solver_opts: dict | None = None, margin: float = 1.0):
    """The P-step: for a fixed gain, the P_j (N+1, 4, 4) of (D), (U), (J) with the largest
    δ-box in R (minimise s, (Jc)ᵀP_0(Jc) ≤ s), the margins of (D), (U) and (J) ``margin`` × the
    defaults; (status, P or None, message)."""
    K = np.asarray(K, dtype=np.float64)
    wm, N = prob.wm, prob.N
    n = wm.t.shape[0] - 1
    D, Di = np.diag(d), np.diag(1.0 / d)
    sdp, par, Ps, s = _p_sdp(N, n)
    At = Di @ (prob.A + B_ERR @ K[None]) @ D
    par["At"].value = At.reshape(-1, 4)
    par["inv_dt"].value = N / wm.T
    par["H"].value = _rows(K, wm) * d[None]
    par["ub2"].value = wm.limits**2 * (1 - margin * EPS_REL)
    par["Xt"].value = Di @ wm.Xi @ D
    par["lam2"].value = prob.lam**2 * (1 - margin * EPS_REL)
    v = Di @ (wm.J @ _CORNERS.T)
    par["L"].value = np.einsum("ic,jc->cij", v, v).reshape(2, 16)
    par["eps"].value = margin * strict_margin(At, EPS_DECAY)
    status, msg = solve(sdp, solver_opts)
    if not status.ok or s.value is None or any(p.value is None for p in Ps):
        return status, None, msg
    Pt = np.stack([0.5 * (p.value + p.value.T) for p in Ps])
    return status, Di @ Pt @ Di, msg


# --- the record and the synthesis -------------------------------------------------------------


class CycleCertificate(NamedTuple):
    """A gain designed for the cycle and its first-order certificate (docs/cycle.md).

    Fields:
      name: the design's name; status: "certified", "infeasible", "solver_error" or
        "check_failed"; K (4,) (u = K e) or None; K0 (4,): the start gain;
      P (N+1, 4, 4) at the segment ends (ξ-errors; R = {eᵀP[0]e ≤ 1}) or None;
      P_state (4, 4): R in post-impact state errors x⁺ − x_ref(0) (:func:`state_metric`) or None;
      lam: the stated λ (ΞᵀP_0Ξ ⪯ λ²P_N); lambda_achieved: √ of the check's step factor;
      radius_delta: the δ-box radius in R (0 unless certified); rho: the spectral radius of
        the return-map Jacobian (``poincare.jacobian_autodiff``, in ξ coordinates); rho_linear:
        of M = ΞΦ(T, 0); history: (z1, z2, z3, z4, radius) of every P-step of the search
        (K = K0 ⊙ exp(z), radius 0 where it did not certify);
      check: :class:`CycleCheck` or None; segments; u_max; seconds; message;
      order: "first" (SPEC §14: a first-order certificate).
    """

    name: str
    status: Status
    K: np.ndarray | None
    K0: np.ndarray
    P: np.ndarray | None
    P_state: np.ndarray | None
    lam: float
    lambda_achieved: float
    radius_delta: float
    rho: float
    rho_linear: float
    history: tuple
    check: CycleCheck | None
    segments: int
    u_max: float
    seconds: float
    message: str
    order: str = "first"

    @property
    def certified(self) -> bool:
        return self.status is Status.CERTIFIED

    @property
    def lambda_(self) -> float:
        return self.lam

    def require(self) -> CycleCertificate:
        """Self if certified, else raise the :class:`Status` error with the message."""
        return require_certified(self, f"cycle design {self.name!r}")


def _outcome(status) -> Status:
    """The record's status of a failed P-step: check_failed, infeasible or solver_error."""
    if status is Status.CHECK_FAILED:
        return Status.CHECK_FAILED
    return Status.of_outcome(status)


def _certified_point(g, K, prob, d, solver_opts):
    """P-step for K, the node check with the shrink, the radius; (P, radius, check, M) or
    (None, status, message, M). A point the check rejects (an inaccurate solve leaves (D) or (J)
    a few margins short) is solved again with the margins ×10, ×100, ×1000."""
    M = prob.wm.Xi @ step_transitions(g, K)[-1]
    for margin in MARGINS:
        status, P, msg = solve_p(K, prob, d, solver_opts, margin)
        if P is None:
            return None, status, msg, M
        chk = check_cycle(P, K, prob, M, 0.0, d)
        if np.isfinite(chk.torque) and chk.torque > 1:  # rounding at the nodes: shrink R
            P = P * chk.torque * (1 + EPS_REL)
        radius = (1 - RADIUS_SHRINK) * box_radius(P[0], prob.wm.J)
        chk = check_cycle(P, K, prob, M, radius, d)
        if chk.certified:
            return P, radius, chk, M
    return None, Status.CHECK_FAILED, f"numpy re-check failed: {chk}", M


def build_cycle(
    g: Gait,
    u_max: float,
    K0,
    *,
    name: str = "cycle",
    evaluations: int = EVALUATIONS,
    step: float = SEARCH_STEP,
    segments: int = SEGMENTS,
    lam: float = STEP_LAMBDA,
    dense: int = DENSE,
    solver_opts: dict | None = None,
) -> CycleCertificate:
    """A constant gain designed for the walking cycle: the gain K = K0 ⊙ exp(z) that maximises
    the certified δ-box radius r(K) of the cycle LMIs (docs/cycle.md §3),

        r(K) = 1/√s*(K),   s*(K) = min s over P_0 … P_N  s.t. (D), (U), (J), (Jc)ᵀP_0(Jc) ≤ s,

    r = 0 where the P-step is infeasible or its point fails :func:`check_cycle`; z by
    Nelder–Mead (scipy) from 0 with initial steps ``step`` (relative changes of each gain
    entry), at most ``evaluations`` P-steps. Every point is re-checked with numpy; the best
    certified point is returned (K0's own when nothing improves it).

    Args:
      g: the gait; u_max: torque limit [Nm]; K0: (4,) start gain (e.g. a registry design);
      name: the design's name; evaluations: P-steps of the search (0: certify K0 only);
      step: the initial simplex size in log-gain; segments: N (divides the gait's grid);
      lam: the stated λ in (0, 1); dense: μ samples per node for the segment boxes;
      solver_opts: CLARABEL options (default ``lmi.CLARABEL_OPTS``).
    Returns:
      :class:`CycleCertificate`, with ρ of the returned gain from ``poincare`` (< 1 whenever
      certified: MᵀP_0M ⪯ λ²P_0 bounds ρ(M) by λ).
    """
    t0 = time.perf_counter()
    K0 = np.asarray(K0, dtype=np.float64).reshape(-1)
    if K0.shape != (4,) or not np.all(np.isfinite(K0)):
        raise InputError(f"K0 must be 4 finite numbers (u = K e), got {K0!r}")
    if not (isinstance(evaluations, (int, np.integer)) and evaluations >= 0):
        raise InputError(f"evaluations must be an integer ≥ 0, got {evaluations!r}")
    prob = cycle_problem(g, u_max, segments, lam, dense)
    d = step_scales(prob.wm.Xi @ step_transitions(g, K0)[-1], prob.lam)
    first = _certified_point(g, K0, prob, d, solver_opts)
    given = {"name": name, "K0": K0, "lam": prob.lam, "segments": prob.N, "u_max": float(u_max)}
    if first[0] is None:
        _, status, msg, M = first
        return CycleCertificate(
            **given,
            status=_outcome(status),
            K=None,
            P=None,
            P_state=None,
            lambda_achieved=np.nan,
            radius_delta=0.0,
            rho=np.nan,
            rho_linear=poincare.spectrum(M)[0],
            history=(),
            check=None,
            seconds=time.perf_counter() - t0,
            message=f"no certificate for the start gain: {msg}",
        )
    best = [(K0, *first)]
    history = [(0.0, 0.0, 0.0, 0.0, float(first[1]))]

    def neg_radius(z):
        K = K0 * np.exp(z)
        pt = _certified_point(g, K, prob, d, solver_opts)
        r = float(pt[1]) if pt[0] is not None else 0.0
        history.append((*(float(v) for v in z), r))
        if pt[0] is not None and r > best[0][2]:
            best[0] = (K, *pt)
        return -r

    if evaluations > 0:
        simplex = np.vstack([np.zeros(4), step * np.eye(4)])
        opt.minimize(
            neg_radius,
            np.zeros(4),
            method="Nelder-Mead",
            options={"maxfev": int(evaluations), "initial_simplex": simplex, "xatol": 1e-3},
        )
    K, P, radius, chk, M = best[0]
    rho = float(np.max(np.abs(np.linalg.eigvals(poincare.jacobian_autodiff(g, K)))))
    return CycleCertificate(
        **given,
        status=Status.CERTIFIED,
        K=K,
        P=P,
        P_state=state_metric(g, P[0]),
        lambda_achieved=float(np.sqrt(max(chk.step_factor, 0.0))),
        radius_delta=float(radius),
        rho=rho,
        rho_linear=poincare.spectrum(M)[0],
        history=tuple(history),
        check=chk,
        seconds=time.perf_counter() - t0,
        message="",
    )
