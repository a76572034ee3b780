"""Vertex LMIs by working set: solve with a few vertices, check all, add the violated ones.

docs/method.md §6 ("Vertices by working set"); the designs and the projector are those of
docs/method.md §6 and §9 (``jaxacro.lmi``).

At the optimum of a polytopic design only a few of the vertex LMIs are active (for the H2 design
on the hull of the 279 samples of μ(t), paper §4.3, a handful). Solving with a working set W of
vertices gives a relaxation of the full problem; if its solution satisfies every vertex LMI
(checked here with numpy, not by the solver), it is feasible for the full problem and hence
optimal for it too. Otherwise the most violated vertices join W and the design is solved again:

    W ← seed;  repeat: (Q, Y) = design(vertices[W]);  r_i = λmax(L̃_i(Q, Y)) rel. Q̃, all i;
               stop if max_i r_i ≤ tol;  W ← W ∪ {the ``add`` most violated i}

with L_i = A_iQ + BY + (A_iQ + BY)ᵀ + R (+ γQ) the vertex LMI (R = I for H2, margin·I for
quadratic stabilisation; γQ with R = 0 for the projector) and L̃_i = T⁻¹L_iT⁻¹ in the scaled
basis of the LMI layer (``lmi.Basis``), the eigenvalue taken relative to Q̃ (the numpy check of
``lmi.certify``; a residual relative to the scale of Q). The returned gain is that of the full
problem to the solver's accuracy; the residual check is the certificate that it is feasible.

Public API:
  ``vertex_residuals``   r_i for all vertices (numpy)
  ``ActiveSetResult``    the design, its working set and the rounds
  ``by_active_set``      the loop around any design function of the LMI layer
  ``h2``                 ``lmi.h2`` by working set
  ``quadratic_min_norm`` ``lmi.quadratic_stabilisation(objective="min_norm")`` by working set
  ``ActiveSetProjector`` ``lmi.Projector`` by working set (sub-projectors cached per set)

Not for ``objective="feasibility"``: a pure feasibility design has no unique answer, so the
relaxation's point differs from the full problem's (it is still certified by the check).
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from . import lmi
from .errordyn import B_ERR, error_matrices
from .errors import InputError, LMISolverError

__all__ = [
    "DEFAULT_TOL",
    "vertex_residuals",
    "ActiveSetResult",
    "by_active_set",
    "seed_vertices",
    "h2",
    "quadratic_min_norm",
    "ActiveSetProjector",
]

# Violation threshold on the scaled residual λmax(T⁻¹ L_i T⁻¹): CLARABEL's tolerances are 1e-9
# in the scaled problem, so residuals below 1e-8 are the solver's own rounding.
DEFAULT_TOL = 1e-8


def _vertices(vertices) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1 or not np.all(np.isfinite(v)):
        raise InputError(f"vertices must be a finite (m, 3) array of (μ1, μ2, μ3), got {v.shape}")
    return v


def vertex_residuals(Q, Y, vertices, rhs: float | None = 1.0, decay: float | None = None):
    """r_i = λmax(L̃_i) relative to Q̃: the whitened largest eigenvalue (``lmi.whitened_max_eig``)
    of the vertex LMI L_i = A_iQ + BY + (A_iQ + BY)ᵀ + rhs·I + decay·Q in the basis of (Q, Y)
    (``lmi.Basis.of``: Q̃ = T⁻¹QT⁻¹ has a unit diagonal).

    Args:
      Q: (4, 4) symmetric positive definite; Y: (4,) (Y = K Q).
      vertices: (m, 3) μ-vertices.
      rhs: the constant term R = rhs·I (1 for H2, the margin for quadratic stabilisation), or
        None; decay: γ of the projector's LMI A_clQ + QA_clᵀ + γQ ⪯ 0, or None.
    Returns:
      (m,) residuals; the vertex LMI L_i ⪯ 0 holds iff r_i ≤ 0.
    """
    Q = np.asarray(Q, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64).reshape(4)
    basis = lmi.Basis.of(Q, Y)
    A = error_matrices(_vertices(vertices))  # (m, 4, 4)
    L = A @ Q + (B_ERR @ Y[None])[None]
    L = L + np.swapaxes(L, -1, -2)
    if rhs is not None:
        L = L + rhs * np.eye(4)[None]
    if decay is not None:
        L = L + decay * Q[None]
    Qt, _ = basis.to_scaled(Q, Y)
    return lmi.whitened_max_eig(basis.congruent(L), Qt)


def seed_vertices(vertices, n: int = 16) -> np.ndarray:
    """The starting working set: every ⌈m/n⌉-th vertex (the hull's vertices follow μ(t) in
    time order, so this samples the whole step) and those extreme in one of μ1, μ2, μ3."""
    v = _vertices(vertices)
    every = np.arange(0, v.shape[0], max(1, -(-v.shape[0] // n)))
    return np.unique(np.concatenate([every, np.argmin(v, axis=0), np.argmax(v, axis=0)]))


class ActiveSetResult(NamedTuple):
    """A design solved by working set.

    Fields:
      result: the ``lmi.LMIResult`` (n_vertices = all vertices; setup_s and solve_s summed over
        the rounds' designs).
      active: indices of the final working set (sorted).
      rounds: number of designs solved.
      history: (working-set size, number of violated vertices) per round.
      max_residual: max_i r_i over all vertices at the answer (≤ tol).
      wall_s: wall time of the whole loop [s] (designs plus checks).
    """

    result: lmi.LMIResult
    active: np.ndarray
    rounds: int
    history: tuple
    max_residual: float
    wall_s: float


def by_active_set(
    design: Callable,
    vertices,
    rhs: float = 1.0,
    *,
    coarse: Callable | None = None,
    seed=None,
    add: int = 8,
    tol: float = DEFAULT_TOL,
    prune: float | None = None,
    max_rounds: int = 30,
) -> ActiveSetResult:
    """Runs ``design(vertices[W])`` on a growing working set W until no vertex LMI is violated.

    Args:
      design: vertices (k, 3) → ``lmi.LMIResult`` (e.g. ``lmi.h2`` with its weights bound).
      vertices: (m, 3) all μ-vertices.
      rhs: the constant term of the design's vertex LMI (see ``vertex_residuals``).
      coarse: a cheaper design used while W grows (e.g. one scaling pass instead of several);
        once its answer violates no vertex, ``design`` is solved on W and checked in turn (and
        W grows further if needed). None: ``design`` throughout.
      seed: initial indices (default ``seed_vertices``).
      add: most violated vertices added per round.
      tol: violation threshold on the scaled residual.
      prune: when the cheap design has settled, the exact one starts from the vertices of W
        with r_i > −prune only (the nearly active ones; the check puts back any that are
        needed); None keeps W.
      max_rounds: bound on the designs solved (then ``LMISolverError``).
    Returns:
      ``ActiveSetResult``. A design that finds no gain on a subset (infeasible, solver error)
      is returned as is: infeasible on a subset implies infeasible on all vertices.
    """
    t0 = time.perf_counter()
    v = _vertices(vertices)
    if add < 1 or max_rounds < 1 or not tol >= 0:
        raise InputError(f"add and max_rounds must be positive and tol ≥ 0, got {add}, {tol}")
    W = seed_vertices(v) if seed is None else np.unique(np.asarray(seed, dtype=int))
    if W.size == 0 or W.min() < 0 or W.max() >= v.shape[0]:
        raise InputError("the seed must be non-empty indices into the vertices")
    setup = solve = 0.0
    history = []
    current = design if coarse is None else coarse
    for rounds in range(1, max_rounds + 1):
        res = current(v[W])
        setup += res.setup_s
        solve += res.solve_s
        if not res.ok:
            if current is not design:  # the cheap design failed: go on with the exact one
                current = design
                history.append((int(W.size), -1))
                continue
            history.append((int(W.size), -1))
            break
        r = vertex_residuals(res.Q, res.Y, v, rhs)
        viol = np.flatnonzero(r > tol)
        viol = viol[~np.isin(viol, W)]
        history.append((int(W.size), int(viol.size)))
        if viol.size == 0:
            if current is design:
                break
            current = design  # W is settled for the cheap design: solve the exact one on it
            if prune is not None:
                near = W[r[W] > -prune]
                W = near if near.size else W
            continue
        worst = viol[np.argsort(r[viol])[::-1][:add]]
        W = np.union1d(W, worst)
    else:
        raise LMISolverError(f"working set did not settle in {max_rounds} rounds ({history})")
    out = dataclasses.replace(res, n_vertices=int(v.shape[0]), setup_s=setup, solve_s=solve)
    max_r = float(np.max(r)) if res.ok else float("nan")
    return ActiveSetResult(out, W, rounds, tuple(history), max_r, time.perf_counter() - t0)


def h2(vertices, wx=None, wu: float = 1.0, **kw) -> ActiveSetResult:
    """``lmi.h2`` (minimise trace(W_xQ) + W_u z, A_iQ + BY + (·)ᵀ + I ⪯ 0) by working set.

    While the working set grows, one scaling pass per design (``max_passes=1``); on the
    settled set the full design. Keyword arguments go to ``by_active_set``.
    """
    kw.setdefault("coarse", lambda vs: lmi.h2(vs, wx=wx, wu=wu, max_passes=1))
    return by_active_set(lambda vs: lmi.h2(vs, wx=wx, wu=wu), vertices, 1.0, **kw)


def quadratic_min_norm(vertices, scale: float = 1.0, margin: float = 1.0, **kw) -> ActiveSetResult:
    """``lmi.quadratic_stabilisation(objective="min_norm")`` (paper (51), minimise ‖Y‖₂) by
    working set. Keyword arguments go to ``by_active_set``."""

    def design(vs, passes=4):
        return lmi.quadratic_stabilisation(vs, "min_norm", scale, margin, max_passes=passes)

    kw.setdefault("coarse", lambda vs: design(vs, 1))
    return by_active_set(design, vertices, margin, **kw)


class ActiveSetProjector:
    """``lmi.Projector`` on a working set of vertices, grown until every vertex LMI holds.

    Same interface as ``lmi.Projector`` (``project``, ``certify``, ``lmi_slack``, ``margin``,
    ``build_s``, ``n_solves``), so it can stand in for it (e.g. in ``jaxacro.refine.refine``).
    The sub-projectors use the same start (Q0, Y0), hence the same basis and metric, and
    differ only in their vertices, so once the answer on W satisfies every vertex LMI (numpy
    check, ``vertex_residuals``) it is an optimum of the full projection (the same one: the
    polished answers of the full and the working-set problems agree to ~1e-8 in K).
    While W grows, sub-projectors with vertex slots (one per capacity 32, 64, 128, …, the vertex
    matrices cvxpy Parameters) take the current W without recompiling; once W has settled, one
    built for W itself (cached). W only grows, and successive targets of a refinement usually
    need the same W, so a step is one small re-solve plus the check (and, for a target that
    must move, the polish on W).

    Args:
      vertices, Q0, Y0: as ``lmi.Projector``; further keywords (margin, q_min, samples,
        solver_opts, extra) go to its sub-projectors; ``polish`` (default True without
        ``extra``): once W holds for CLARABEL's answer, it is refined to the exact optimum on W
        (``lmi.Projector.refine``, docs/method.md §9) and checked again, so that the polished
        full projector's answer is reproduced far below CLARABEL's accuracy in K.
      seed: initial indices (default: the ``n_seed`` vertices with the largest residual at the
        start (Q0, Y0), i.e. the ones closest to active).
      add, tol: as ``by_active_set``.
    """

    def __init__(
        self,
        vertices,
        Q0,
        Y0,
        *,
        seed=None,
        n_seed: int = 12,
        add: int = 8,
        tol: float = DEFAULT_TOL,
        **projector,
    ):
        t0 = time.perf_counter()
        self.vertices = _vertices(vertices)
        self.Q0 = np.asarray(Q0, dtype=np.float64)
        self.Y0 = np.asarray(Y0, dtype=np.float64).reshape(4)
        self.polish = bool(projector.pop("polish", projector.get("extra") is None))
        if self.polish and projector.get("extra") is not None:
            raise InputError("polish is for the projection without extra constraints")
        self._kw = projector
        default = inspect.signature(lmi.Projector).parameters["margin"].default
        self.margin = float(projector.get("margin", default))
        self.samples = projector.get("samples")
        self.add, self.tol = int(add), float(tol)
        if seed is None:
            r = vertex_residuals(self.Q0, self.Y0, self.vertices, None, self.margin)
            seed = np.argsort(r)[::-1][: max(1, n_seed)]
        self.active = np.unique(np.asarray(seed, dtype=int))
        self._cache: dict = {}
        self._fixed: dict = {}
        self._settled = False
        self.n_solves = 0
        self._projector(self.active, fixed=False)
        self.build_s = time.perf_counter() - t0

    def _projector(self, W: np.ndarray, fixed: bool) -> lmi.Projector:
        """The sub-projector for W. While W grows: one per capacity (32, 64, 128, … vertex
        slots, at most all vertices), built once and given W's vertices (no recompiling).
        Once W has settled (the last step needed no new vertex): one built for W itself
        (``fixed``; its re-solves are cheaper than through the slots), cached."""
        if fixed:
            key = tuple(W.tolist())
            if key not in self._fixed:
                self._fixed[key] = lmi.Projector(self.vertices[W], self.Q0, self.Y0, **self._kw)
            return self._fixed[key]
        m = self.vertices.shape[0]
        cap = min(max(32, 1 << int(np.ceil(np.log2(W.size)))), m)
        if cap not in self._cache:
            self._cache[cap] = lmi.Projector(
                self.vertices[W], self.Q0, self.Y0, capacity=cap, **self._kw
            )
        else:
            self._cache[cap].set_vertices(self.vertices[W])
        return self._cache[cap]

    @property
    def n_subprojectors(self) -> int:
        """Sub-projectors built so far (by capacity and for settled working sets)."""
        return len(self._cache) + len(self._fixed)

    def residuals(self, K, Q) -> np.ndarray:
        """``vertex_residuals`` of the projector's LMI at (Q, KQ), every vertex."""
        K = np.asarray(K, dtype=np.float64).reshape(4)
        Q = np.asarray(Q, dtype=np.float64)
        return vertex_residuals(Q, K @ Q, self.vertices, None, self.margin)

    def objective(self, K_t, K, Q) -> float:
        """The projection's objective ‖(Y − K_t Q) N‖²_F at (K, Q), Y = KQ, in the metric N of
        ``lmi.Projector`` (N = Q̃₀⁻¹ diag(1/(d|K₀|)) r in its scaled basis): the quantity both
        the full and the working-set projections minimise."""
        b = lmi.Basis.of(self.Q0, self.Y0)
        K0 = np.linalg.solve(self.Q0, self.Y0)
        Qt0, _ = b.to_scaled(self.Q0, self.Y0)
        N = np.linalg.inv(Qt0) @ np.diag(1.0 / (b.d * np.abs(K0))) * b.r
        Q = np.asarray(Q, dtype=np.float64)
        Qt, Yh = b.to_scaled(Q, np.asarray(K, dtype=np.float64).reshape(4) @ Q)
        kt = np.asarray(K_t, dtype=np.float64).reshape(4) * b.d / b.r
        return float(np.sum(((Yh - kt @ Qt)[None] @ N) ** 2))

    def lmi_slack(self, K, Q) -> float:
        """As ``lmi.Projector.lmi_slack`` over every vertex: ≥ 0 iff all vertex LMIs hold."""
        return float(-np.max(self.residuals(K, Q)))

    def certify(self, K, Q) -> lmi.Certificate:
        """``lmi.certify`` of K with P = Q⁻¹ on every vertex and the samples."""
        return lmi.certify(K, self.vertices, self.samples, Q=Q)

    def project(self, K_t, Q=None, force_sdp: bool = False) -> lmi.Projection:
        """``lmi.Projector.project`` for all vertices, solved on the working set; solve_s is
        the wall time of the SDP rounds, checks and any new sub-projector."""
        if Q is not None and not force_sdp and self.lmi_slack(K_t, Q) > 0:
            return lmi.Projection(
                np.asarray(K_t, dtype=np.float64).reshape(4),
                np.asarray(Q, dtype=np.float64),
                False,
                0.0,
                0.0,
                lmi.Status.OPTIMAL,
            )
        t0 = time.perf_counter()
        grew = False
        while True:
            sub = self._projector(self.active, fixed=self._settled and not grew)
            res = sub.project(K_t, None, True)  # CLARABEL's answer on W
            self.n_solves += 1
            viol = self._violated(res)
            if viol.size == 0 and self.polish:  # W holds: polish on W and check once more
                res = sub.refine(K_t, res)
                viol = self._violated(res)
            if viol.size == 0:
                self._settled = not grew
                return res._replace(solve_s=time.perf_counter() - t0)
            self.active = np.union1d(self.active, viol[: self.add])
            grew = True

    def _violated(self, res: lmi.Projection) -> np.ndarray:
        """The vertices outside W whose LMI the answer violates, the most violated first."""
        r = self.residuals(res.K, res.Q)
        viol = np.flatnonzero(r > self.tol)
        viol = viol[~np.isin(viol, self.active)]
        return viol[np.argsort(r[viol])[::-1]]
