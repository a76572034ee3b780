"""Vertex LMIs by working set: solve with a few vertices, check all, add the violated ones.

docs/method.md §6 ("Vertices by working set"); the designs and the projector are those of
docs/method.md §6 and §9 (``jaxacro.lmi``).

At the optimum of a polytopic design only a few of the vertex LMIs are active (for the H2 design
on the hull of the 279 samples of μ(t), paper §4.3, a handful). Solving with a working set W of
vertices gives a relaxation of the full problem; if its solution satisfies every vertex LMI
(checked here with numpy, not by the solver), it is feasible for the full problem and hence
optimal for it too. Otherwise the most violated vertices join W and the design is solved again:

    W ← seed;  repeat: (Q, Y) = one scaled pass on vertices[W] in the basis of the last answer;
               r_i = λmax(L̃_i(Q, Y)) rel. Q̃, all i;
               stop if max_i r_i ≤ tol and K moved by ≤ ktol since the last pass on the same W;
               W ← W ∪ {the ``add`` most violated i}

with L_i = A_iQ + BY + (A_iQ + BY)ᵀ + R (+ γQ) the vertex LMI (R = I for H2, margin·I for
quadratic stabilisation; γQ with R = 0 for the projector) and L̃_i = T⁻¹L_iT⁻¹ in the scaled
basis of the LMI layer (``lmi.Basis``), the eigenvalue taken relative to Q̃ (the numpy check of
``lmi.certify``; a residual relative to the scale of Q). Each pass is the scaled pass of
``lmi.h2`` / ``lmi.quadratic_stabilisation``, so the passes of the loop are at once the rescaling
iterations of the full designs (docs/method.md §6), which stop when K changes by less than ktol.

The sub-problems are handed to CLARABEL directly (``conic_solve``: each LMI an affine matrix
F0 + Σ_k x_k F_k ⪰ 0 assembled in numpy, with CLARABEL's default tolerances of the LMI layer,
``lmi.CLARABEL_OPTS``): a new working set costs no modelling (cvxpy's canonicalisation of a
design grows with the vertices and costs more than the solve itself). The full designs of
``jaxacro.lmi`` are the references; ``h2(..., seed=all)`` and
``projection.ActiveSetProjector(..., every_vertex=True)`` solve the full problems through this
same path (for a fair comparison).

Public API:
  ``vertex_residuals``   r_i for all vertices (numpy); ``matrix_residuals`` the same for the
                         vertex matrices A(μ_i); ``vertex_array``, ``working_set`` checked inputs
  ``conic_solve``        minimise ½xᵀPx + cᵀx s.t. affine LMIs (and second-order cones), CLARABEL
  ``ConicSolution``      its answer
  ``ActiveSetResult``    the design, its working set and the rounds
  ``by_active_set``      the loop around a one-pass design
  ``h2``                 ``lmi.h2`` by working set
  ``quadratic_min_norm`` ``lmi.quadratic_stabilisation(objective="min_norm")`` by working set
  ``ActiveSetProjector`` ``projection.Projector`` by working set (one per target, warm
                         started); it lives in ``jaxacro.projection`` with the projector (the
                         map back onto the certified set) and is re-exported here

Not for ``objective="feasibility"``: a pure feasibility design has no unique answer, so the
relaxation's point differs from the full problem's (it is still certified by the check).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import clarabel
import numpy as np
import scipy.sparse as sp

from . import lmi
from . import validate as V
from .errordyn import B_ERR, error_matrices
from .errors import InputError, LMISolverError, Status

__all__ = [
    "DEFAULT_TOL",
    "vertex_residuals",
    "conic_solve",
    "ConicSolution",
    "ActiveSetResult",
    "by_active_set",
    "seed_vertices",
    "vertex_array",
    "working_set",
    "matrix_residuals",
    "h2",
    "quadratic_min_norm",
]

# Violation threshold on the scaled residual λmax(T⁻¹ L_i T⁻¹): CLARABEL's tolerances are 1e-9
# in the scaled problem, so residuals below 1e-8 are the solver's own rounding.
DEFAULT_TOL = 1e-8


def vertex_array(vertices) -> np.ndarray:
    """The μ-vertices checked: a finite float64 array (m, 3) of (μ1, μ2, μ3), else InputError."""
    return np.asarray(
        V.batch("vertices", vertices, 3, what="a finite (m, 3) array of (μ1, μ2, μ3)")
    )


def working_set(seed, m: int) -> np.ndarray:
    """A working set checked: the sorted unique indices of ``seed``, non-empty integers in
    [0, m) (InputError otherwise)."""
    what = f"non-empty integer indices into the {m} vertices"
    a = V.array("seed", seed, what=what)
    if a.ndim != 1 or a.size == 0 or not np.all(a == np.round(a)) or a.min() < 0 or a.max() >= m:
        raise InputError(f"seed must be {what}, got {V.show(seed)}")
    return np.unique(a.astype(int))


def matrix_residuals(Q, Y, A, rhs, decay) -> np.ndarray:
    """``vertex_residuals`` for the vertex matrices A (m, 4, 4) = A(μ_i) (``errordyn``), rhs and
    decay already checked (floats or None): the numpy check shared by the working-set designs
    and ``projection.ActiveSetProjector``."""
    Q = np.asarray(V.matrix("Q", Q, 4, symmetric_pd=True))
    Y = np.asarray(V.vector("Y", Y, 4))
    basis = lmi.Basis.of(Q, Y)
    L = A @ Q + (B_ERR @ Y[None])[None]
    L = L + np.swapaxes(L, -1, -2)
    if rhs is not None:
        L = L + rhs * np.eye(4)[None]
    if decay is not None:
        L = L + decay * Q[None]
    Qt, _ = basis.to_scaled(Q, Y)
    return lmi.whitened_max_eig(basis.congruent(L), Qt)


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
    rhs = V.number("rhs", rhs, none=True)
    decay = V.number("decay", decay, none=True)
    return matrix_residuals(Q, Y, error_matrices(vertex_array(vertices)), rhs, decay)


def seed_vertices(vertices, n: int = 16) -> np.ndarray:
    """The starting working set: every ⌈m/n⌉-th vertex (the hull's vertices follow μ(t) in
    time order, so this samples the whole step) and those extreme in one of μ1, μ2, μ3."""
    v = vertex_array(vertices)
    n = V.count("n", n)
    every = np.arange(0, v.shape[0], max(1, -(-v.shape[0] // n)))
    return np.unique(np.concatenate([every, np.argmin(v, axis=0), np.argmax(v, axis=0)]))


# ----------------------------------------------------------------------------------------------
# The direct conic path: affine LMIs in numpy, CLARABEL without a modelling layer


def _svec(n: int):
    """CLARABEL's PSD-triangle order (upper triangle by columns) and weights (√2 off the
    diagonal): rows, cols, weights, each (n(n+1)/2,)."""
    rows, cols = np.array([(i, j) for j in range(n) for i in range(j + 1)]).T
    return rows, cols, np.where(rows == cols, 1.0, np.sqrt(2.0))


def _sym_basis() -> np.ndarray:
    """(10, 4, 4): E_ii and E_ij + E_ji (i < j) in CLARABEL's triangle order; Q̃ = Σ q_k E_k."""
    rows, cols, _ = _svec(4)
    E = np.zeros((10, 4, 4))
    E[np.arange(10), rows, cols] = 1.0
    E[np.arange(10), cols, rows] = 1.0
    return E


_E10 = _sym_basis()
_STATUS = {
    "Solved": Status.OPTIMAL,
    "AlmostSolved": Status.OPTIMAL_INACCURATE,
    "PrimalInfeasible": Status.INFEASIBLE,
    "AlmostPrimalInfeasible": Status.INFEASIBLE,
    "DualInfeasible": Status.INFEASIBLE,
    "AlmostDualInfeasible": Status.INFEASIBLE,
}


class ConicSolution(NamedTuple):
    """What ``conic_solve`` returns: status (``Status``), x (n,) or None unless it is ok,
    iterations, setup_s (assembly of the data) and solve_s (CLARABEL) [s], the solver's status."""

    status: Status
    x: np.ndarray | None
    iterations: int
    setup_s: float
    solve_s: float
    detail: str


def conic_solve(
    c, blocks, P=None, soc=None, eq=None, solver_opts: dict | None = None
) -> ConicSolution:
    """minimise ½xᵀPx + cᵀx  s.t.  F0_j + Σ_k x_k F_jk ⪰ 0 for every LMI block j,
    (s0, s) = b − A x in the second-order cone s0 ≥ ‖s‖ and A_eq x = b_eq (both optional);
    CLARABEL, directly.

    Args:
      c: (n,); blocks: a list of (F0 (m, p, p), Fk (m, n' ≤ n, p, p)) groups of m LMIs of
        size p (symmetric; in the first n' entries of x); P: (n, n) positive semidefinite or
        None; soc: (A (q, n), b (q,)) or None; eq: (A_eq (e, n), b_eq (e,)) or None;
      solver_opts: CLARABEL settings (default ``lmi.CLARABEL_OPTS``).
    Returns: ``ConicSolution``.
    """
    t0 = time.perf_counter()
    c = np.asarray(V.vector("c", c))
    n = c.shape[0]
    rows_A, rows_b, cones = [], [], []
    if eq is not None:
        rows_A.append(np.asarray(eq[0], dtype=np.float64))
        rows_b.append(np.asarray(eq[1], dtype=np.float64))
        cones.append(clarabel.ZeroConeT(rows_b[-1].shape[0]))
    for F0, Fk in blocks:
        m, k, p = F0.shape[0], Fk.shape[1], F0.shape[-1]
        i, j, w = _svec(p)
        rows_b.append((F0[:, i, j] * w).ravel())
        Ak = -(Fk[:, :, i, j] * w).transpose(0, 2, 1).reshape(-1, k)
        rows_A.append(np.pad(Ak, ((0, 0), (0, n - k))))
        cones += [clarabel.PSDTriangleConeT(p)] * m
    if soc is not None:
        rows_A.append(np.asarray(soc[0], dtype=np.float64))
        rows_b.append(np.asarray(soc[1], dtype=np.float64))
        cones.append(clarabel.SecondOrderConeT(rows_b[-1].shape[0]))
    A = sp.csc_matrix(np.concatenate(rows_A))
    Pm = sp.csc_matrix((n, n)) if P is None else sp.csc_matrix(np.triu(P))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    for key, val in (lmi.CLARABEL_OPTS if solver_opts is None else solver_opts).items():
        setattr(settings, key, val)
    t1 = time.perf_counter()
    sol = clarabel.DefaultSolver(Pm, c, A, np.concatenate(rows_b), cones, settings).solve()
    t2 = time.perf_counter()
    status = _STATUS.get(str(sol.status), Status.SOLVER_ERROR)
    x = np.asarray(sol.x, dtype=np.float64) if status.ok else None
    return ConicSolution(
        status=status,
        x=x,
        iterations=int(sol.iterations),
        setup_s=t1 - t0,
        solve_s=t2 - t1,
        detail=str(sol.status),
    )


def _vertex_blocks(A_all, basis: lmi.Basis, rhs: float, n: int):
    """−(Ã_iQ̃ + rB̃Ŷ + (·)ᵀ + rhs·T⁻²) ⪰ 0 in x = (q (10), ŷ (4), …) of size n ≥ 14: the
    vertex LMIs of ``lmi.vertex_lmis`` as (F0 (m, 4, 4), Fk (m, n, 4, 4))."""
    d, r = basis
    At = basis.similar(A_all)
    m = At.shape[0]
    Fk = np.zeros((m, n, 4, 4))
    AE = At[:, None] @ _E10[None]
    Fk[:, :10] = -(AE + np.swapaxes(AE, -1, -2))
    BE = (r * B_ERR[:, 0] / d)[None, :, None] * np.eye(4)[:, None, :]  # r B̃ e_jᵀ
    Fk[:, 10:14] = -(BE + np.swapaxes(BE, -1, -2))[None]
    F0 = np.broadcast_to(-rhs * basis.congruent(np.eye(4)), (m, 4, 4))
    return F0, Fk


def _unpack(x, basis: lmi.Basis):
    """(Q, Y, K) of x = (q, ŷ, …): Q = T Q̃ T and Y = r Ŷ T as in ``lmi.h2``'s passes."""
    Tm = np.diag(basis.d)
    Q = Tm @ np.tensordot(x[:10], _E10, 1) @ Tm
    Q = 0.5 * (Q + Q.T)
    Y = basis.r * (x[10:14] * basis.d)
    return Q, Y, np.linalg.solve(Q, Y)


def _h2_pass(A_all, basis, s, wx, wu, opts):
    """One scaled pass of ``lmi.h2`` in x = (q, ŷ, z): minimise (trace(TW_xT Q̃) + W_u r² z)/s
    s.t. [[z, Ŷ], [Ŷᵀ, Q̃]] ⪰ 0 and the vertex LMIs with R = I."""
    d, r = basis
    W = np.diag(d) @ wx @ np.diag(d)
    scale = s if s is not None else float(np.trace(W) + wu * r**2)
    c = np.concatenate([np.einsum("ij,kji->k", W, _E10), np.zeros(4), [wu * r**2]]) / scale
    Fk = np.zeros((1, 15, 5, 5))
    Fk[0, :10, 1:, 1:] = _E10
    Fk[0, 10:14, 0, 1:] = Fk[0, 10:14, 1:, 0] = np.eye(4)
    Fk[0, 14, 0, 0] = 1.0
    blocks = [(np.zeros((1, 5, 5)), Fk), _vertex_blocks(A_all, basis, 1.0, 15)]
    return conic_solve(c, blocks, solver_opts=opts)


def _min_norm_pass(A_all, basis, s, scale, margin, opts):
    """One scaled pass of ``lmi.quadratic_stabilisation(objective="min_norm")`` in
    x = (q, ŷ, t): minimise t s.t. t ≥ r‖Ŷ T‖₂/s, Q̃ ⪰ scale·T⁻², the vertex LMIs (R = margin·I)."""
    d, r = basis
    sc = s if s is not None else r * float(np.linalg.norm(d))
    Fk = np.zeros((1, 15, 4, 4))
    Fk[0, :10] = _E10
    q_block = (-scale * basis.congruent(np.eye(4))[None], Fk)
    soc_A = np.zeros((5, 15))
    soc_A[0, 14] = -1.0
    soc_A[1:, 10:14] = -np.diag(r * d / sc)
    c = np.zeros(15)
    c[14] = 1.0
    blocks = [q_block, _vertex_blocks(A_all, basis, margin, 15)]
    return conic_solve(c, blocks, soc=(soc_A, np.zeros(5)), solver_opts=opts)


class ActiveSetResult(NamedTuple):
    """A design solved by working set.

    Fields:
      result: the ``lmi.LMIResult`` (n_vertices = all vertices; setup_s: assembly of the conic
        data, solve_s: the whole loop, n_passes: the scaled solves of the loop).
      active: indices of the final working set (sorted).
      rounds: number of scaled solves (passes) of the loop.
      history: (working-set size, number of violated vertices) per round.
      max_residual: max_i r_i over all vertices at the answer: ≤ tol outside the working set,
        the solver's own residual (about 1e-7) on the working set's vertices.
      wall_s: wall time of the whole loop [s] (solves plus checks).
    """

    result: lmi.LMIResult
    active: np.ndarray
    rounds: int
    history: tuple
    max_residual: float
    wall_s: float

    @property
    def status(self) -> Status:
        """The design's :class:`Status` (``result.status``)."""
        return self.result.status

    @property
    def certified(self) -> bool:
        """A gain was found that satisfies every vertex LMI (numpy check, ``result.certified``)."""
        return self.result.certified

    def require(self) -> ActiveSetResult:
        """Return self if a gain was found, else raise the design's error (``result.require``)."""
        self.result.require()
        return self


def by_active_set(
    step: Callable,
    vertices,
    rhs: float,
    objective: Callable,
    name: str,
    ref: Callable,
    *,
    seed=None,
    add: int = 8,
    tol: float = DEFAULT_TOL,
    ktol: float = 1e-6,
    max_rounds: int = 30,
) -> ActiveSetResult:
    """Runs one scaled pass ``step(A[W], basis, s)`` per round on a growing working set W until
    no vertex LMI is violated and K has settled (module docstring).

    Args:
      step: (A (k, 4, 4), ``lmi.Basis``, s: objective scale or None) → ``ConicSolution`` in
        x = (q (10), ŷ (4), …) (``_h2_pass``, ``_min_norm_pass``).
      vertices: (m, 3) all μ-vertices.
      rhs: the constant term of the design's vertex LMI (see ``vertex_residuals``).
      objective: (Q, Y) → the design's objective in the original variables.
      name: the design's name; ref: A_all → (Q, Y) of the first basis (as ``lmi``).
      seed: initial indices (default ``seed_vertices``; all of them: the full problem).
      add: most violated vertices added per round.
      tol: violation threshold on the scaled residual; ktol: relative change of K between two
        passes on the same W that stops the loop (``lmi.h2``'s default).
      max_rounds: bound on the passes (then ``LMISolverError``).
    Returns:
      ``ActiveSetResult``. A pass that finds no gain on a subset (infeasible, solver error) is
      returned as is (status and message, no gain): infeasible on a subset implies infeasible
      on all vertices.
    """
    t0 = time.perf_counter()
    v = vertex_array(vertices)
    add, max_rounds = V.count("add", add), V.count("max_rounds", max_rounds)
    tol, ktol = V.number("tol", tol, nonneg=True), V.number("ktol", ktol, positive=True)
    W = seed_vertices(v) if seed is None else working_set(seed, v.shape[0])
    A = error_matrices(v)
    basis, s, prev_K, prev_W = lmi.Basis.of(*ref(A)), None, None, None
    setup = 0.0
    history = []
    for rounds in range(1, max_rounds + 1):
        sol = step(A[W], basis, s)
        setup += sol.setup_s
        if not sol.status.ok:
            history.append((int(W.size), -1))
            st = Status.of_outcome(sol.status)
            msg = f"no gain on {W.size} of the vertices (CLARABEL: {sol.detail}). {st.message}"
            nv, wall = v.shape[0], time.perf_counter() - t0
            res = lmi.LMIResult.failed(
                name, st, msg, n_vertices=nv, setup_s=setup, solve_s=wall, n_passes=rounds,
                iterations=0,
            )  # fmt: skip
            return ActiveSetResult(
                result=res,
                active=W,
                rounds=rounds,
                history=tuple(history),
                max_residual=float("nan"),
                wall_s=wall,
            )
        Q, Y, K = _unpack(sol.x, basis)
        r = matrix_residuals(Q, Y, A, rhs, None)
        viol = np.flatnonzero(r > tol)
        viol = viol[~np.isin(viol, W)]
        history.append((int(W.size), int(viol.size)))
        same = prev_W is not None and np.array_equal(prev_W, W)
        if viol.size == 0 and same and np.linalg.norm(K - prev_K) <= ktol * np.linalg.norm(K):
            break
        obj = objective(Q, Y)
        basis, s, prev_K, prev_W = lmi.Basis.of(Q, Y), obj if obj > 0 else None, K, W
        if viol.size:
            W = np.union1d(W, viol[np.argsort(r[viol])[::-1][:add]])
    else:
        raise LMISolverError(f"working set did not settle in {max_rounds} rounds ({history})")
    wall = time.perf_counter() - t0
    res = lmi.LMIResult(
        design=name,
        status=sol.status,
        K=K,
        Q=Q,
        Y=Y,
        objective=objective(Q, Y),
        n_vertices=v.shape[0],
        setup_s=setup,
        solve_s=wall,
        n_passes=rounds,
        iterations=sol.iterations,
    )
    return ActiveSetResult(
        result=res,
        active=W,
        rounds=rounds,
        history=tuple(history),
        max_residual=float(np.max(r)),
        wall_s=wall,
    )


def h2(vertices, wx=None, wu: float = 1.0, solver_opts: dict | None = None, **kw):
    """``lmi.h2`` (minimise trace(W_xQ) + W_u z, A_iQ + BY + (·)ᵀ + I ⪯ 0) by working set.

    Keyword arguments go to ``by_active_set`` (``seed=np.arange(m)``: the full problem on the
    same path). Returns ``ActiveSetResult``.
    """
    wx, wu = lmi.h2_weights(wx, wu)

    def step(A, basis, s):
        return _h2_pass(A, basis, s, wx, wu, solver_opts)

    def ref(A):
        return lmi.initial_scaling(A, wx, wu)

    objective = lmi.h2_objective(wx, wu)
    return by_active_set(step, vertices, 1.0, objective, "h2", ref, **kw)


def quadratic_min_norm(
    vertices, scale: float = 1.0, margin: float = 1.0, solver_opts: dict | None = None, **kw
) -> ActiveSetResult:
    """``lmi.quadratic_stabilisation(objective="min_norm")`` (paper (51), minimise ‖Y‖₂) by
    working set. Keyword arguments go to ``by_active_set``."""
    scale = V.number("scale", scale, positive=True)
    margin = V.number("margin", margin, positive=True)

    def step(A, basis, s):
        return _min_norm_pass(A, basis, s, scale, margin, solver_opts)

    def ref(A):
        return lmi.initial_scaling(A, None, 1.0)

    name = "quadratic-min_norm"
    return by_active_set(step, vertices, margin, lmi.y_norm, name, ref, **kw)
