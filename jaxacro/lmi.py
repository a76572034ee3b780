"""LMI designs for the polytopic error dynamics and their independent certificate.

docs/method.md §6 (paper (48)–(54), §4.3). For the vertices A_i = A(μ_i) of a polytope in μ-space
and B = (0, 0, 0, 1)ᵀ, with Q = P⁻¹ and Y = K Q (so u = K e):

- quadratic stabilisation (51): Q ⪰ scale·I, A_iQ + BY + (A_iQ + BY)ᵀ ⪯ −margin·I for all i;
  as a pure feasibility problem (``objective="feasibility"``, the answer depends on the solver) or
  deterministically (``objective="min_norm"``: minimise ‖Y‖₂, a bound on ‖K‖₂ = ‖Y Q⁻¹‖₂ since
  Q ⪰ I when scale = 1);
- H2 (§4.3): minimise trace Z s.t. [[Z, CQ + DY], [(CQ + DY)ᵀ, Q]] ⪰ 0 and
  A_iQ + BY + (A_iQ + BY)ᵀ + I ⪯ 0, with [C | D] = [[W_x^½, 0], [0, W_u^½]]. Since
  trace Z ≥ trace(W_x Q) + W_u Y Q⁻¹ Yᵀ with equality at the optimum, we solve the equivalent
  minimise trace(W_x Q) + W_u z s.t. [[z, Y], [Yᵀ, Q]] ⪰ 0 (a 5×5 instead of a 9×9 block);
- the projector, the nearest certified gain to a target gain (the map back of the gradient
  refinement, docs/method.md §9), is :mod:`jaxacro.projection`; ``lmi.Projector`` and
  ``lmi.Projection`` remain as re-exported names (imported on first use: the projection builds
  on this module).

Every SDP here is posed in one diagonally scaled basis (:class:`Basis`): Q = T Q̃ T, Y = r Ŷ T,
T = diag(d), with d = sqrt(diag Q) and r = max|Y/d| of a reference solution; the LMIs transform
by congruence, A_iQ + BY + (·)ᵀ + R ⪯ 0 ⇔ Ã_iQ̃ + rB̃Ŷ + (·)ᵀ + T⁻¹RT⁻¹ ⪯ 0 with Ã = T⁻¹AT,
B̃ = T⁻¹B (:func:`vertex_lmis`). At the default parameters Q spans five decades and the gains
reach 1e5, so the designs iterate: the first basis comes from the LQR gain of the mean vertex, each
solution gives the next basis, and two or three passes converge.

Failure policy: a design never returns a gain it cannot stand behind. If the problem is
infeasible or the solver fails, :class:`LMIResult` has ``status`` :class:`Status.INFEASIBLE` /
:class:`Status.SOLVER_ERROR`, ``K = None`` and a ``message`` that says what to try;
``result.require()`` raises :class:`LMIInfeasibleError` / :class:`LMISolverError`. The projector
(:mod:`jaxacro.projection`), whose callers loop, raises.

The certificate (:func:`certify`) does not trust the solver: it recomputes the closed-loop
Lyapunov inequalities from K and Q (or any P) with numpy at every vertex and every sample of μ(t).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import NamedTuple

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from . import validate as V
from .errordyn import B_ERR, error_matrices
from .errors import (
    InputError,
    LMIError,
    LMIInfeasibleError,
    LMISolverError,
    SolverError,
    Status,
    check_status,
    require_certified,
)

__all__ = [
    "CLARABEL_OPTS",
    "Status",
    "LMIError",
    "LMIInfeasibleError",
    "LMISolverError",
    "LMIResult",
    "Basis",
    "vertex_lmis",
    "whitened_max_eig",
    "Certificate",
    "quadratic_stabilisation",
    "h2",
    "polish_h2",
    "certify",
    "lyapunov_for_gain",
    "lqr",
    "solve",
    "vertex_matrices",
    "real_array",
    "h2_weights",
    "h2_objective",
    "initial_scaling",
    "lyapunov_start",
    "y_norm",
]

# Explicit CLARABEL tolerances (its defaults are 1e-8); tighter makes the flat H2 problems
# report "optimal_inaccurate" without improving the gain.
CLARABEL_OPTS = dict(tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9, max_iter=200)

_CVXPY_STATUS = {
    cp.OPTIMAL: Status.OPTIMAL,
    cp.OPTIMAL_INACCURATE: Status.OPTIMAL_INACCURATE,
    cp.INFEASIBLE: Status.INFEASIBLE,
    cp.INFEASIBLE_INACCURATE: Status.INFEASIBLE,
    cp.UNBOUNDED: Status.INFEASIBLE,
    cp.UNBOUNDED_INACCURATE: Status.INFEASIBLE,
}


@dataclasses.dataclass(frozen=True)
class LMIResult:
    """Result of an LMI design (immutable).

    Attributes:
      design: e.g. "h2", "quadratic-min_norm".
      status: a :class:`Status` (a ``str``: "optimal", "optimal_inaccurate", "infeasible" or
        "solver_error").
      K: gain, shape (4,), u = K e; None unless a solution was found.
      Q: shape (4, 4), Q = P⁻¹; None unless a solution was found.
      Y: shape (4,), Y = K Q; None unless a solution was found.
      objective: objective value in the original (unscaled) variables (H2: the squared H2 norm).
      n_vertices: number of vertices.
      setup_s: modelling time (cvxpy problem construction) summed over passes [s].
      solve_s: total wall time of the design (all scaling passes) [s].
      n_passes: number of scaled solves performed.
      iterations: interior-point iterations of the last pass.
      message: why no gain is returned and what to try (empty when a gain is returned).
    """

    design: str
    status: Status
    K: np.ndarray | None
    Q: np.ndarray | None
    Y: np.ndarray | None
    objective: float | None
    n_vertices: int
    setup_s: float
    solve_s: float
    n_passes: int
    iterations: int
    message: str = ""

    @classmethod
    def failed(
        cls,
        design: str,
        status: Status,
        message: str,
        *,
        n_vertices: int,
        setup_s: float,
        solve_s: float,
        n_passes: int,
        iterations: int,
    ) -> LMIResult:
        """The result of a design that found no gain: K, Q, Y and objective None, ``status`` the
        failed solve's (``Status.of_outcome``: infeasible, else solver_error)."""
        return cls(
            design=design,
            status=Status.of_outcome(status),
            message=message,
            **dict.fromkeys(("K", "Q", "Y", "objective")),  # no gain
            n_vertices=n_vertices,
            setup_s=setup_s,
            solve_s=solve_s,
            n_passes=n_passes,
            iterations=iterations,
        )

    @property
    def ok(self) -> bool:
        """A gain was found (``status`` optimal or optimal_inaccurate)."""
        return self.K is not None

    @property
    def certified(self) -> bool:
        """The design stands behind its gain: one was found (the independent check of the gain
        on the vertices and samples is :func:`certify`)."""
        return self.ok

    def require(self) -> LMIResult:
        """Return self if a gain was found, else raise LMIInfeasibleError / LMISolverError."""
        if self.K is None:
            raise Status(self.status).error(f"{self.design}: {self.status}. {self.message}")
        return self


# ----------------------------------------------------------------------------------------------
# Shared numerics: the scaled basis, the vertex LMIs, the whitened eigenvalue check


class Basis(NamedTuple):
    """The diagonally scaled basis of an SDP in (Q, Y): Q = T Q̃ T, Y = r Ŷ T, T = diag(d).

    d (4,): the state scales (sqrt(diag Q) of a reference solution); r: the gain scale
    (max |Y/d|). In this basis every entry of (Q̃, Ŷ) of the reference is O(1).
    """

    d: np.ndarray
    r: float

    @classmethod
    def of(cls, Q, Y) -> Basis:
        """The basis of a reference solution (Q (4, 4), Y (4,))."""
        Q = np.asarray(Q, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64).reshape(4)
        d = np.sqrt(np.clip(np.diag(Q), 1e-300, None))
        return cls(d, max(float(np.max(np.abs(Y / d))), 1e-12))

    @classmethod
    def unit(cls) -> Basis:
        """T = I, r = 1 (the unscaled problem)."""
        return cls(np.ones(4), 1.0)

    def similar(self, A) -> np.ndarray:
        """T⁻¹ A T for matrices A (..., 4, 4)."""
        return np.asarray(A, dtype=np.float64) * (self.d[None, :] / self.d[:, None])

    def congruent(self, R) -> np.ndarray:
        """T⁻¹ R T⁻¹ for matrices R (..., 4, 4)."""
        Ti = 1.0 / self.d
        return Ti[:, None] * np.asarray(R, dtype=np.float64) * Ti[None, :]

    def to_scaled(self, Q, Y) -> tuple[np.ndarray, np.ndarray]:
        """(Q, Y) → (Q̃, Ŷ) = (T⁻¹QT⁻¹, Y T⁻¹ / r)."""
        Q = np.asarray(Q, dtype=np.float64)
        return Q / np.outer(self.d, self.d), np.asarray(Y, dtype=np.float64).reshape(
            4
        ) / self.d / self.r

    def from_scaled(self, Qt, Yh) -> tuple[np.ndarray, np.ndarray]:
        """(Q̃, Ŷ) → (Q, Y) = (T Q̃ T symmetrised, r Ŷ T), the inverse of :meth:`to_scaled`."""
        Q = np.asarray(Qt, dtype=np.float64) * np.outer(self.d, self.d)
        Q = 0.5 * (Q + Q.T)
        return Q, self.r * np.asarray(Yh, dtype=np.float64).reshape(4) * self.d


def vertex_lmis(A_all, basis: Basis, Qt, Yh, rhs=None, decay: float | None = None) -> list:
    """The vertex LMIs A_iQ + BY + (A_iQ + BY)ᵀ + R + γQ ⪯ 0 in the scaled basis, for every i.

    Posed as Ã_iQ̃ + rB̃Ŷ + (·)ᵀ + T⁻¹RT⁻¹ + γQ̃ ⪯ 0 (a congruence with T⁻¹, paper (51)).

    Args:
      A_all: (m, 4, 4) vertex matrices A(μ_i).
      basis: the scaled basis; Qt (4, 4) symmetric and Yh (1, 4): cvxpy variables of Q̃, Ŷ.
      rhs: R (4, 4) or None (quadratic stabilisation: margin·I; H2: I).
      decay: γ or None; with it V = eᵀQ⁻¹e decays at least at the rate γ at every vertex.
    Returns:
      list of m cvxpy constraints.
    """
    d, r = basis.d, basis.r
    Ti = np.diag(1.0 / d)
    Bt = Ti @ B_ERR
    R = None if rhs is None else Ti @ np.asarray(rhs, dtype=np.float64) @ Ti
    cons = []
    for Ai in A_all:
        At = Ti @ Ai @ np.diag(d)  # T⁻¹AT as a matrix product (the cvxpy constant)
        L = At @ Qt + r * (Bt @ Yh)
        M = L + L.T
        if R is not None:
            M = M + R
        if decay is not None:
            M = M + decay * Qt
        cons.append(M << 0)
    return cons


def whitened_max_eig(M, S) -> np.ndarray:
    """Largest eigenvalue of M relative to S ≻ 0: max λ of L⁻¹ M L⁻ᵀ, S = L Lᵀ (Cholesky).

    The generalised eigenvalues of M v = λ S v, computed through the whitening (accurate when S
    is well conditioned, i.e. in the scaled basis). Args: M (..., 4, 4) symmetric, S (4, 4).
    Returns: (...,) the largest eigenvalue of each M.
    """
    Li = np.linalg.inv(np.linalg.cholesky(S))
    G = Li @ M @ Li.T
    return np.linalg.eigvalsh(0.5 * (G + np.swapaxes(G, -1, -2)))[..., -1]


def solve(problem: cp.Problem, solver_opts: dict | None) -> tuple[Status, str]:
    """Solve a cvxpy problem with CLARABEL: (its :class:`Status`, a detail for messages).

    ``solver_opts``: CLARABEL settings (None: :data:`CLARABEL_OPTS`). cvxpy's "may be
    inaccurate" warning is silenced: the status says so and the certificate decides. The one
    solve of every cvxpy SDP of the package (designs, projector, torque-limit and cycle
    certificates)."""
    opts = CLARABEL_OPTS if solver_opts is None else solver_opts
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError as err:
        return Status.SOLVER_ERROR, str(err).split("\n")[0]
    return _CVXPY_STATUS.get(problem.status, Status.SOLVER_ERROR), f"(CLARABEL: {problem.status})"


def vertex_matrices(vertices) -> np.ndarray:
    """A(μ_i) (m, 4, 4) of μ-vertices (m, 3) (or one vertex (3,)), checked (InputError)."""
    what = "a finite real array of shape (m, 3) of (μ1, μ2, μ3) (or one vertex (3,))"
    v = V.array("vertices", vertices, what=what)
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise InputError(f"vertices must be {what}, got {V.show(vertices)}")
    return error_matrices(v)


def lqr(A, wx=None, wu=1.0):
    """LQR gain K (u = K e) and Riccati solution P for (A, B_ERR) via scipy's CARE.

    The independent reference of the H2 design: for one vertex, the H2 LMI optimum is
    K = −W_u⁻¹ BᵀP with AᵀP + PA − P B W_u⁻¹ Bᵀ P + W_x = 0.
    """
    A = V.matrix("A", A, 4)
    wx, wu = h2_weights(wx, wu)
    r = np.atleast_2d(wu)
    try:
        P = sla.solve_continuous_are(A, B_ERR, wx, r)
    except (ValueError, np.linalg.LinAlgError) as err:
        raise SolverError(
            f"lqr: the Riccati equation has no stabilising solution ({err})"
        ) from None
    K = -np.linalg.solve(r, B_ERR.T @ P)
    return K[0], P


def lyapunov_start(solve_lyapunov, A, Q) -> np.ndarray | None:
    """``solve_lyapunov(A, Q)`` (scipy's continuous or discrete Lyapunov solver) if it succeeds
    and is finite and ≻ 0, else None: the start basis of the iterated scaled solves."""
    try:
        Q0 = solve_lyapunov(A, Q)
        if np.all(np.isfinite(Q0)) and np.min(np.linalg.eigvalsh(Q0)) > 0:
            return Q0
    except (ValueError, np.linalg.LinAlgError):
        pass
    return None


def initial_scaling(A_all, wx, wu):
    """(Q, Y) of the LQR design at the mean vertex of A_all (m, 4, 4): the first scaled basis
    of the iterated designs (Q = I, Y = 1 if the LQR or its Lyapunov equation fails)."""
    try:
        K0, _ = lqr(A_all.mean(axis=0), wx, wu)
    except (ValueError, np.linalg.LinAlgError, SolverError):
        return np.eye(4), np.ones(4)
    Acl = A_all.mean(axis=0) + B_ERR @ K0[None]
    Q0 = lyapunov_start(sla.solve_continuous_lyapunov, Acl, -np.eye(4))
    return (np.eye(4), np.ones(4)) if Q0 is None else (Q0, K0 @ Q0)


def _design(
    name: str,
    vertices,
    build,
    q_y_ref,
    max_passes: int,
    ktol: float,
    solver_opts: dict | None,
    single: bool = False,
) -> LMIResult:
    """Scaled solve, iterated: ``build(A_all, basis, s)`` → (problem, Qt, Yh, objective_fn)."""
    t0 = time.perf_counter()
    max_passes = V.count("max_passes", max_passes)
    ktol = V.number("ktol", ktol, positive=True)
    if solver_opts is not None and not isinstance(solver_opts, dict):
        V.instance("solver_opts", solver_opts, dict, "a dict of CLARABEL settings or None")
    A_all = vertex_matrices(vertices)
    basis = Basis.of(*q_y_ref(A_all))
    s = None
    setup = 0.0
    best = None  # (status, Q, Y, K, objective, iters)
    status, msg, iters, n = Status.SOLVER_ERROR, "", 0, 0
    for n in range(1, max_passes + 1):
        ts = time.perf_counter()
        prob, Qt, Yh, obj_of = build(A_all, basis, s)
        setup += time.perf_counter() - ts
        status, msg = solve(prob, solver_opts)
        iters = getattr(prob.solver_stats, "num_iters", 0) or 0
        if status is Status.INFEASIBLE:
            break  # infeasible at once (best is None), or a rescaled pass failed: keep best
        if not status.ok or Qt.value is None:
            if best is not None:
                break
            # the first scaled pass failed: retry unscaled once
            if n == 1:
                basis = Basis.unit()
                continue
            break
        # T Q̃ T and r Ŷ T as in Basis.from_scaled, written as matrix products: the last-bit
        # rounding of the published Table 1 gains (the designs iterate, so it carries through)
        Tm = np.diag(basis.d)
        Qn = Tm @ Qt.value @ Tm
        Qn = 0.5 * (Qn + Qn.T)
        Yn = basis.r * (Yh.value.reshape(4) * basis.d)
        try:
            Kn = np.linalg.solve(Qn, Yn)  # K = Y Q⁻¹ (Q symmetric)
        except np.linalg.LinAlgError:
            status, msg = Status.SOLVER_ERROR, "Q is singular."
            break
        objn = obj_of(Qn, Yn)
        converged = best is not None and np.linalg.norm(Kn - best[3]) <= ktol * np.linalg.norm(Kn)
        best = (status, Qn, Yn, Kn, objn, iters)
        if converged or single:
            break
        basis = Basis.of(Qn, Yn)
        s = objn if objn is not None and objn > 0 else None
    elapsed = time.perf_counter() - t0
    nv = A_all.shape[0]
    if best is None:
        st = Status.of_outcome(status)
        what = (
            "no Q ≻ 0, Y satisfy the vertex LMIs (paper (51)) with the requested margin"
            if st is Status.INFEASIBLE
            else "no usable solution"
        )
        message = f"{what} {msg}. {st.message}"
        return LMIResult.failed(
            name, st, message, n_vertices=nv, setup_s=setup, solve_s=elapsed, n_passes=n,
            iterations=iters,
        )  # fmt: skip
    st, Qb, Yb, Kb, ob, it = best
    return LMIResult(
        design=name,
        status=st,
        K=Kb,
        Q=Qb,
        Y=Yb,
        objective=ob,
        n_vertices=nv,
        setup_s=setup,
        solve_s=elapsed,
        n_passes=n,
        iterations=it,
        message="",
    )


def h2(
    vertices,
    wx=None,
    wu: float = 1.0,
    max_passes: int = 4,
    ktol: float = 1e-6,
    solver_opts: dict | None = None,
) -> LMIResult:
    """H2 design over the vertices (docs/method.md §6, paper §4.3), iterated diagonal scaling.

    minimise trace(W_x Q) + W_u z  s.t.  [[z, Y], [Yᵀ, Q]] ⪰ 0,
    A_iQ + BY + (A_iQ + BY)ᵀ + I ⪯ 0 for all vertices i;  K = Y Q⁻¹.

    Args:
      vertices: (m, 3) μ-vertices.
      wx: state weight W_x (4, 4), symmetric positive semidefinite; default I4.
      wu: input weight W_u > 0; default 1.
      max_passes: maximal number of rescaled solves; ktol: relative change of K that stops them.
      solver_opts: CLARABEL settings (default :data:`CLARABEL_OPTS`).
    Returns:
      :class:`LMIResult` (objective = trace(W_x Q) + W_u Y Q⁻¹ Yᵀ, the squared H2 norm bound).
    """
    wx, wu = h2_weights(wx, wu)

    def build(A_all, basis, s):
        d, r = basis
        Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
        Yh = cp.Variable((1, 4), name="Yh")
        z = cp.Variable((1, 1), name="z")
        Tm = np.diag(d)
        scale = s if s is not None else float(np.trace(Tm @ wx @ Tm) + wu * r**2)
        cons = [cp.bmat([[z, Yh], [Yh.T, Qt]]) >> 0]
        cons += vertex_lmis(A_all, basis, Qt, Yh, rhs=np.eye(4))
        obj = (cp.trace((Tm @ wx @ Tm) @ Qt) + wu * r**2 * z[0, 0]) / scale
        return cp.Problem(cp.Minimize(obj), cons), Qt, Yh, h2_objective(wx, wu)

    def ref(A_all):
        return initial_scaling(A_all, wx, wu)

    return _design("h2", vertices, build, ref, max_passes, ktol, solver_opts)


def h2_weights(wx, wu) -> tuple[np.ndarray, float]:
    """The H2 weights checked (InputError): W_x (default I4) symmetric positive semidefinite
    4×4, W_u > 0."""
    what = "a symmetric positive semidefinite 4×4 matrix or None (I4)"
    wx = np.eye(4) if wx is None else np.asarray(V.matrix("wx", wx, 4, what=what))
    if not np.allclose(wx, wx.T) or np.min(np.linalg.eigvalsh(wx)) < 0:
        raise InputError(f"wx must be {what}, got {V.show(wx)}")
    return wx, V.number("wu", wu, positive=True)


def h2_objective(wx, wu):
    """(Q, Y) → trace(W_x Q) + W_u Y Q⁻¹ Yᵀ, the squared H2 norm of the design (§4.3)."""

    def f(Q, Y):
        return float(np.trace(wx @ Q) + wu * Y @ np.linalg.solve(Q, Y))

    return f


def quadratic_stabilisation(
    vertices,
    objective: str = "min_norm",
    scale: float = 1.0,
    margin: float = 1.0,
    max_passes: int = 4,
    ktol: float = 1e-6,
    solver_opts: dict | None = None,
) -> LMIResult:
    """Quadratic stabilisation over the vertices, paper (51) (docs/method.md §6).

    Q ⪰ scale·I,  A_iQ + BY + (A_iQ + BY)ᵀ ⪯ −margin·I for all i;  K = Y Q⁻¹.

    The LMIs are homogeneous in (Q, Y); ``scale`` and ``margin`` fix the normalisation explicitly.
    ``objective="feasibility"`` returns the feasible point CLARABEL stops at with zero objective
    in the LQR-scaled basis (as the paper's feasibility design: reproducible for fixed solver
    version and settings, but solver dependent; it lands deep inside the feasible set, with
    large gains); ``"min_norm"`` (deterministic) minimises ‖Y‖₂, which bounds
    ‖K‖₂ ≤ ‖Y‖₂ ‖Q⁻¹‖₂ ≤ ‖Y‖₂ / scale.
    """
    V.choice("objective", objective, ("min_norm", "feasibility"))
    scale = V.number("scale", scale, positive=True)
    margin = V.number("margin", margin, positive=True)

    def build(A_all, basis, s):
        d, r = basis
        Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
        Yh = cp.Variable((1, 4), name="Yh")
        Ti = np.diag(1.0 / d)
        cons = [Qt >> scale * (Ti @ Ti)]
        cons += vertex_lmis(A_all, basis, Qt, Yh, rhs=margin * np.eye(4))
        if objective == "min_norm":
            sc = s if s is not None else r * float(np.linalg.norm(d))
            obj = cp.Minimize(r * cp.norm(Yh @ np.diag(d), 2) / sc)
        else:
            obj = cp.Minimize(0)
        return cp.Problem(obj, cons), Qt, Yh, y_norm

    def ref(A_all):
        Q0, Y0 = initial_scaling(A_all, None, 1.0)
        return Q0, Y0

    # feasibility: the first successful scaled pass is the answer (rescaling would move it)
    single = objective == "feasibility"
    return _design(
        f"quadratic-{objective}", vertices, build, ref, max_passes, ktol, solver_opts, single
    )


def y_norm(Q, Y):
    """(Q, Y) → ‖Y‖₂, the objective of ``quadratic_stabilisation(objective="min_norm")``."""
    return float(np.linalg.norm(Y))


# ----------------------------------------------------------------------------------------------
# Certificate


class Certificate(NamedTuple):
    """Independent check of a gain (numpy only, no solver).

    Fields:
      certified: P ≻ 0 and every Lyapunov matrix is negative definite (beyond rounding).
      margin: −max λ of (A_i+BK)ᵀP + P(A_i+BK) relative to P (generalised eigenvalues
        M v = λ P v), i.e. the guaranteed exponential decay rate of V = eᵀPe [1/s]; scale and
        basis invariant. Positive iff the vertex and sample inequalities all hold.
      max_eig: the plain quantity, max λ((A_i+BK)ᵀP + P(A_i+BK)) over vertices and samples, with
        P as given (P = Q⁻¹); it carries P's arbitrary scale.
      worst_vertex, worst_sample: margins at the worst vertex / sample (sample: nan if none).
      n_checked: number of matrices checked.
    """

    certified: bool
    margin: float
    max_eig: float
    worst_vertex: float
    worst_sample: float
    n_checked: int

    status = check_status

    def require(self) -> Certificate:
        """Return self if certified, else raise :class:`LMISolverError` (check_failed)."""
        return require_certified(self, "lmi.certify", f"(margin {self.margin:.3g})")


def real_array(name: str, v, shape: tuple) -> np.ndarray:
    """``v`` checked as a finite float64 array of ``shape`` (InputError naming ``name``); a row
    gain (1, 4) is accepted for (4,) (u = K e)."""
    if shape == (4,) and np.shape(v) == (1, 4) and not isinstance(v, str):
        v = np.asarray(v)[0]  # a row gain u = K e
    return np.asarray(V.array(name, v, shape))


def _certify_inputs(K, Q, P):
    """K (4,) (or (1, 4)) and exactly one of Q, P (4, 4): finite, symmetric, positive diagonal."""
    if K is None:
        raise InputError("K is None (the design found no gain)")
    K = real_array("K", K, (4,))
    if (Q is None) == (P is None):
        raise InputError("give exactly one of Q or P")
    name = "Q" if Q is not None else "P"
    M = real_array(name, Q if Q is not None else P, (4, 4))
    if np.max(np.abs(M - M.T)) > 1e-8 * np.max(np.abs(M)):
        raise InputError(f"{name} must be symmetric")
    if not np.all(np.diag(M) > 0):
        raise InputError(f"{name} must be positive definite; its diagonal is {np.diag(M)}")
    return (K, M, None) if name == "Q" else (K, None, M)


def certify(K, vertices, samples=None, Q=None, P=None, rtol: float = 1e-10) -> Certificate:
    """Check (A_i + BK)ᵀP + P(A_i + BK) ≺ 0 at every vertex and sample of μ (docs/method.md §6).

    Give Q (then P = Q⁻¹, computed in the basis that makes Q unit-diagonal, where it is well
    conditioned) or P directly (e.g. from :func:`lyapunov_for_gain`). Negativity is checked after
    a diagonal congruence T(·)T (Sylvester's law of inertia: the signs of the eigenvalues do not
    change) in which P has unit diagonal, where the eigenvalues are computed accurately even
    though Q spans five decades. "certified" requires P ≻ 0 and margin > rtol·‖Ãcl‖.
    """
    K, Q, P = _certify_inputs(K, Q, P)
    if Q is not None:
        t = np.sqrt(np.abs(np.diag(Q)))  # basis e = T ẽ with T = diag(t)
        try:
            Pt = np.linalg.inv(Q / np.outer(t, t))
        except np.linalg.LinAlgError:
            raise InputError("Q is singular (not positive definite)") from None
    else:
        t = 1.0 / np.sqrt(np.abs(np.diag(P)))
        Pt = P * np.outer(t, t)
    basis = Basis(t, 1.0)
    Pt = 0.5 * (Pt + Pt.T)
    P_full = Pt / np.outer(t, t)
    # shapes and finiteness checked with a clear error (a NaN could never pass, but should say so)
    A_sets = [vertex_matrices(vertices)]
    if samples is not None:
        A_sets.append(vertex_matrices(samples))
    pmin = float(np.min(np.linalg.eigvalsh(Pt)))
    res = []
    raw = -np.inf
    scale = 0.0
    for A in A_sets:
        Acl = A + B_ERR @ K[None]
        At = basis.similar(Acl)  # T⁻¹ Acl T
        Mt = np.swapaxes(At, -1, -2) @ Pt + Pt @ At
        scale = max(scale, float(np.max(np.linalg.norm(At, 2, axis=(-2, -1)))))
        res.append(-float(np.max(whitened_max_eig(Mt, Pt))) if pmin > 0 else -np.inf)
        M = np.swapaxes(Acl, -1, -2) @ P_full + P_full @ Acl
        raw = max(raw, float(np.max(np.linalg.eigvalsh(0.5 * (M + np.swapaxes(M, -1, -2))))))
    margin = min(res)
    ok = bool(pmin > 0 and np.isfinite(margin) and margin > rtol * max(scale, 1.0))
    n = sum(A.shape[0] for A in A_sets)
    return Certificate(
        certified=ok,
        margin=margin,
        max_eig=raw,
        worst_vertex=res[0],
        worst_sample=res[1] if len(res) > 1 else float("nan"),
        n_checked=n,
    )


def lyapunov_for_gain(K, vertices, samples=None, max_passes: int = 4, solver_opts=None):
    """A common Lyapunov matrix for a given gain, as Q = P⁻¹, or None if none is found.

    minimise trace Q s.t. (A_i+BK)Q + Q(A_i+BK)ᵀ + I ⪯ 0 at every vertex (Q ≻ 0 follows when
    the closed loops are Hurwitz), solved in the iterated diagonally scaled basis of the designs.
    For checking a gain that came without a Q (e.g. a tuned one). The answer is returned only
    if :func:`certify` (which does not trust the solve) accepts it on the vertices (and samples).
    """
    K = real_array("K", K, (4,))
    max_passes = V.count("max_passes", max_passes)
    A_all = vertex_matrices(vertices)
    Acl = A_all + B_ERR @ K[None]
    basis = Basis.unit()
    Acl0 = Acl.mean(axis=0)
    if np.max(np.linalg.eigvals(Acl0).real) < 0:
        Q0 = sla.solve_continuous_lyapunov(Acl0, -np.eye(4))
        if np.all(np.diag(Q0) > 0):
            basis = Basis(np.sqrt(np.diag(Q0)), 1.0)
    Q, s = None, None
    for _ in range(max_passes):
        Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
        R = basis.congruent(np.eye(4))
        cons = [At @ Qt + Qt @ At.T + R << 0 for At in basis.similar(Acl)]
        sc = s if s is not None else float(np.sum(basis.d**2))
        prob = cp.Problem(cp.Minimize(cp.trace(np.diag(basis.d**2) @ Qt) / sc), cons)
        status, _ = solve(prob, solver_opts)
        if not status.ok or Qt.value is None:
            break
        Q, _ = basis.from_scaled(Qt.value, np.zeros(4))
        if np.any(np.diag(Q) <= 0):
            break
        basis, s = Basis(np.sqrt(np.diag(Q)), 1.0), float(np.trace(Q))
    if Q is None or not certify(K, vertices, samples, Q=Q).certified:
        return None
    return Q


# ----------------------------------------------------------------------------------------------
# Polishing of the H2 optimum (a log-barrier Newton path from the interior-point answer)


def polish_h2(res: LMIResult, vertices, wx=None, wu: float = 1.0, gap_rel: float = 1e-11):
    """Refine an H2 solution by barrier path following with exact Newton steps (JAX, float64).

    minimise t·f(Q̃, Ŷ)/f₀ − Σ_i log det(−L̃_i) − log det Q̃ for t increasing 100-fold until the
    duality-gap bound m/t (m = 4·(n_vertices + 1)) is below ``gap_rel`` (or the line search
    reaches the rounding floor, when the last iterate is kept); f = trace(W_xQ) +
    W_u Y Q⁻¹ Yᵀ eliminates z. Started from (1 + δ)·(Q, Y) of the interior-point answer, which is
    strictly feasible (the LMI is A_iQ + BY + (·)ᵀ ⪯ −I). Returns a new :class:`LMIResult`
    (design "h2-polished") — the reference for how accurate CLARABEL's gain is.
    """
    import jax
    import jax.numpy as jnp

    V.instance("res", res, LMIResult)
    res.require()
    wx, wu = h2_weights(wx, wu)
    gap_rel = V.number("gap_rel", gap_rel, positive=True)
    t0 = time.perf_counter()
    A_all = vertex_matrices(vertices)
    basis = Basis.of(res.Q, res.Y)
    d, r = basis
    At = jnp.asarray(basis.similar(A_all))
    Bt = jnp.asarray(B_ERR / d[:, None])
    R = jnp.asarray(basis.congruent(np.eye(4)))
    W = jnp.asarray(np.diag(d) @ wx @ np.diag(d))
    f0 = float(res.objective)
    iu = np.triu_indices(4)

    def unpack(x):
        Q = jnp.zeros((4, 4)).at[iu].set(x[:10])
        Q = Q + Q.T - jnp.diag(jnp.diag(Q))
        return Q, x[10:]

    def fobj(x):
        Q, Y = unpack(x)
        return (jnp.trace(W @ Q) + wu * r**2 * Y @ jnp.linalg.solve(Q, Y)) / f0

    def barrier(x):
        Q, Y = unpack(x)
        L = At @ Q + (r * Bt @ Y[None, :])[None]
        L = L + jnp.swapaxes(L, -1, -2) + R[None]
        c1 = jnp.linalg.cholesky(-L)
        c2 = jnp.linalg.cholesky(Q)
        ld = 2 * jnp.sum(jnp.log(jnp.diagonal(c1, axis1=-2, axis2=-1)))
        ld2 = 2 * jnp.sum(jnp.log(jnp.diag(c2)))
        v = -ld - ld2
        return jnp.where(jnp.isfinite(v), v, jnp.inf)

    def F(x, t):
        return t * fobj(x) + barrier(x)

    gF = jax.jit(jax.grad(F))
    hF = jax.jit(jax.hessian(F))
    Fj = jax.jit(F)

    Qs, Ys = basis.to_scaled(res.Q, res.Y)
    gamma = 1.0 + 1e-7
    x = None
    for _ in range(40):
        xc = jnp.asarray(np.concatenate([(gamma * Qs)[iu], gamma * Ys]))
        if np.isfinite(float(barrier(xc))):
            x = xc
            break
        gamma = 1.0 + 10 * (gamma - 1.0)
    if x is None:
        raise LMISolverError(
            "polish_h2: no strictly feasible start found. " + Status.SOLVER_ERROR.message
        )
    m = 4 * (A_all.shape[0] + 1)
    t = m * 1e6
    newton = 0
    stalled = False
    while True:
        for _ in range(50):
            g = gF(x, t)
            H = hF(x, t)
            dx = -jnp.linalg.solve(H, g)
            lam2 = float(-g @ dx)
            newton += 1
            if lam2 / 2 < 1e-11:
                break
            if not np.isfinite(lam2):
                stalled = True
                break
            step, f_old, accepted = 1.0, float(Fj(x, t)), False
            while step > 1e-12:
                xn = x + step * dx
                fn = float(Fj(xn, t))
                if np.isfinite(fn) and fn <= f_old - 0.25 * step * lam2:
                    accepted = True
                    break
                step *= 0.5
            if not accepted:  # rounding floor reached at this t: keep the last iterate
                stalled = True
                break
            x = xn
        if stalled or m / t < gap_rel:
            break
        t *= 100.0
    Qv, Yv = unpack(x)
    Q, Y = basis.from_scaled(np.asarray(Qv), np.asarray(Yv))
    K = np.linalg.solve(Q, Y)
    elapsed = time.perf_counter() - t0
    obj = h2_objective(wx, wu)(Q, Y)
    return LMIResult(
        design="h2-polished",
        status=Status.OPTIMAL,
        K=K,
        Q=Q,
        Y=Y,
        objective=obj,
        n_vertices=A_all.shape[0],
        setup_s=0.0,
        solve_s=elapsed,
        n_passes=1,
        iterations=newton,
        message="",
    )
