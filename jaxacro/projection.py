"""The map back onto the certified set: the nearest gain that the vertex LMIs certify.

docs/method.md §9 (the map back of the gradient refinement) and §6 ("Vertices by working set").
One concept, two solvers of the same problem

    argmin ‖(Y − K_t Q) N‖²_F  s.t.  A_iQ + BY + (A_iQ + BY)ᵀ + γQ ⪯ 0 for every vertex i,
                                     T⁻¹QT⁻¹ ⪰ q_min·I,  trace(T⁻¹QT⁻¹) = 4,

- :class:`Projector`: built once in cvxpy (K_t a DPP Parameter) over every vertex, optionally
  with extra convex constraints (the torque-limit region of :mod:`jaxacro.satcert`) and a polish
  of CLARABEL's answer to the exact optimum (barrier path following, :func:`_polish_projection`);
- :class:`ActiveSetProjector`: the same problem on a working set of vertices per target, handed
  to CLARABEL directly (:func:`jaxacro.activeset.conic_solve`), grown until the numpy check of
  every vertex LMI holds (the working-set machinery of :mod:`jaxacro.activeset`).

Both return a :class:`Projection`, and both certify their answers independently
(:func:`jaxacro.lmi.certify`). ``jaxacro.lmi.Projector`` and
``jaxacro.activeset.ActiveSetProjector`` are re-exported names of these classes.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import cvxpy as cp
import numpy as np

from . import activeset
from . import validate as V
from .errordyn import B_ERR, error_matrices
from .errors import InputError, Status, require_certified
from .lmi import (
    Basis,
    Certificate,
    certify,
    real_array,
    solve,
    vertex_lmis,
    vertex_matrices,
    whitened_max_eig,
)

__all__ = [
    "POLISH_BELOW",
    "ExtraConstraints",
    "Projection",
    "Projector",
    "ActiveSetProjector",
]


class Projection(NamedTuple):
    """What :meth:`Projector.project` returns.

    Fields: K (4,) the projected gain, Q (4, 4) its Lyapunov matrix (P = Q⁻¹ certifies K with
    decay rate γ up to the solver's tolerance); sdp: whether the SDP ran (False: the target
    already satisfied the LMIs with the given Q and is returned as it is); solve_s: SDP wall time
    [s] (0 without SDP); distance: ‖(K − K_t) ⊘ K₀‖, the relative gain change made; status: a
    :class:`Status` (OPTIMAL when no SDP ran); extra: the values of the extra constraints' own
    variables at the solution, by cvxpy name (None when no SDP ran).
    """

    K: np.ndarray
    Q: np.ndarray
    sdp: bool
    solve_s: float
    distance: float
    status: Status
    extra: dict | None = None

    @property
    def certified(self) -> bool:
        """The solver returned a point (``status`` ok); the projectors raise otherwise, and
        their ``certify`` is the independent check of (K, Q)."""
        return self.status.ok

    def require(self) -> Projection:
        """Return self if ``certified``, else raise the status's error."""
        return require_certified(self, "projection", "")


def _trace_free_basis() -> np.ndarray:
    """(9, 4, 4) a basis of the symmetric 4×4 matrices with zero trace: E_ij + E_ji (i < j) and
    E_kk − E_33 (k < 3). Q̃ = I + Σ_k x_k S_k has trace 4 for every x."""
    S = []
    for i, j in zip(*np.triu_indices(4, 1), strict=True):
        E = np.zeros((4, 4))
        E[i, j] = E[j, i] = 1.0
        S.append(E)
    for k in range(3):
        E = np.zeros((4, 4))
        E[k, k], E[3, 3] = 1.0, -1.0
        S.append(E)
    return np.array(S)


_S9 = _trace_free_basis()


def _coords(Qt, Yh) -> np.ndarray:
    """(Q̃, Ŷ) → x (13,) with Q̃ = I + Σ_k x_k S_k (the trace-4 part of Q̃) and Ŷ = x[9:]."""
    Qt = np.asarray(Qt, dtype=np.float64)
    off = Qt[np.triu_indices(4, 1)]
    return np.concatenate([off, np.diag(Qt)[:3] - 1.0, np.asarray(Yh, dtype=np.float64).ravel()])


def _projection_blocks(At, Bt, margin: float, q_min: float):
    """The projection's LMIs as F(x) = F0 + Σ_k x_k F_k ⪰ 0 in x (13,) of :func:`_coords`.

    Blocks 0..m−1: F_i = −(Ã_iQ̃ + rB̃Ŷ + (·)ᵀ + γQ̃) for the vertices; block m: Q̃ − q_min I.
    Args: At (m, 4, 4) = Ã_i; Bt (4,) = r·B̃; margin γ; q_min.
    Returns: F0 (m + 1, 4, 4), Fk (m + 1, 13, 4, 4).
    """
    S = _S9
    m = At.shape[0]
    Fk = np.empty((m + 1, 13, 4, 4))
    AS = At[:, None] @ S[None]  # (m, 9, 4, 4)
    Fk[:m, :9] = -(AS + np.swapaxes(AS, -1, -2) + margin * S[None])
    BE = Bt[None, :, None] * np.eye(4)[:, None, :]  # (4 [j], 4, 4): r B̃ e_jᵀ
    Fk[:m, 9:] = -(BE + np.swapaxes(BE, -1, -2))[None]
    Fk[m, :9], Fk[m, 9:] = S, 0.0
    AI = At + np.swapaxes(At, -1, -2) + margin * np.eye(4)[None]
    F0 = np.concatenate([-AI, ((1.0 - q_min) * np.eye(4))[None]])
    return F0, Fk


def _projection_objective(kt):
    """f(x) = (e0 + J x) G (e0 + J x)ᵀ with e0 + J x = Ŷ − k_t Q̃: (J (4, 13), e0 (4,))."""
    kt = np.asarray(kt, dtype=np.float64).reshape(4)
    return np.concatenate([-(kt @ _S9).T, np.eye(4)], axis=1), -kt


def _polish_projection(F0, Fk, J, e0, G, x_c, x_0, gap_rel: float = 1e-6, max_newton: int = 30):
    """The projection's optimum to high accuracy: barrier path following, exact Newton steps.

    In x (13,) of :func:`_coords` (the trace equality eliminated) the projection of
    :class:`Projector` is: minimise f(x) = (Ŷ − k_t Q̃) G (Ŷ − k_t Q̃)ᵀ (G = N Nᵀ) subject to
    F_i(x) ≻ 0 (:func:`_projection_blocks`, all affine in x). For t increasing tenfold, damped
    Newton steps minimise t·f/f_c − Σ log det F(x), from the interior-point answer x_c (moved
    towards the strictly feasible start x_0 if it is not strictly feasible), docs/method.md §9;
    stops when the duality-gap bound ν/t (ν = 4 per block) is below ``gap_rel`` or at the
    rounding floor. All in numpy: the gradient is −Σ tr(F⁻¹F_k), the Hessian
    Σ tr(F⁻¹F_kF⁻¹F_l) (Cholesky-whitened).

    Args: F0, Fk of :func:`_projection_blocks` (any subset of the blocks); J, e0 of
      :func:`_projection_objective`; G (4, 4); x_c, x_0 (13,). Returns: x (13,), or None if
      no strictly feasible start is found or the objective does not decrease (then the caller
      keeps x_c).
    """
    m = F0.shape[0] - 1
    H_f = 2.0 * J.T @ G @ J

    def fval(x):
        e = e0 + J @ x
        return float(e @ G @ e)

    def chol(x):
        F = F0 + np.einsum("k,mkij->mij", x, Fk)
        try:
            return np.linalg.cholesky(F)
        except np.linalg.LinAlgError:
            return None

    x = None
    for lam in (0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 0.5):
        xs = (1.0 - lam) * x_c + lam * x_0
        if chol(xs) is not None:
            x = xs
            break
    if x is None:
        return None
    fs = max(fval(x_c), 1e-300)
    nu = 4.0 * (m + 1)

    def newton(x, t):
        """The Newton step of t·f/f_s + φ at x and its squared decrement (t None: the t of
        the central point nearest x, least squares in the metric of φ's Hessian)."""
        Li = np.linalg.inv(chol(x))
        W = (Li[:, None] @ Fk @ np.swapaxes(Li, -1, -2)[:, None]).reshape(m + 1, 13, 16)
        g_f, g_b = 2.0 * J.T @ G @ (e0 + J @ x) / fs, -np.einsum("mkii->k", W.reshape(-1, 13, 4, 4))
        Wk = W.transpose(1, 0, 2).reshape(13, -1)
        H_b = Wk @ Wk.T
        if t is None:
            u, w = np.linalg.solve(H_b, g_f), np.linalg.solve(H_b, g_b)
            return max(-float(g_f @ w) / float(g_f @ u), nu)
        g = t * g_f + g_b
        dx = -np.linalg.solve(t * H_f / fs + H_b, g)
        return dx, float(-g @ dx)

    def path(x):
        t = newton(x, None)
        while True:
            last = np.inf
            for _ in range(max_newton):  # damped Newton: stays feasible (self-concordance)
                dx, lam2 = newton(x, t)
                if not np.isfinite(lam2):
                    return x
                if lam2 < 1e-8 or (lam2 < 1e-3 and lam2 >= last):  # centred, or rounding
                    break
                xn = x + dx / (1.0 + np.sqrt(lam2))
                if chol(xn) is None:  # rounding at the boundary: keep the last iterate
                    return x
                x, last = xn, lam2
            if nu / t < gap_rel:
                return x
            t *= 10.0

    try:
        x = path(x)
    except np.linalg.LinAlgError:
        return None
    return x if fval(x) <= fs * (1.0 + 1e-6) else None


POLISH_BELOW = 1e-6
"""A projection that moves the target by less than this (‖(K − K_t) ⊘ K₀‖) is not polished: the
target is then certified by some Q and is its own projection, which the SDP finds to ~1e-9."""

ExtraConstraints = Callable[[cp.Variable, cp.Variable, Basis], Sequence[cp.Constraint]]


class Projector:
    """The nearest gain to a target K_t that the vertex LMIs certify with decay rate γ.

    :meth:`project` solves, over Q (4, 4) symmetric and Y (1, 4),

        argmin  ‖(Y − K_t Q) N‖²_F
        s.t.    A_iQ + BY + (A_iQ + BY)ᵀ + γQ ⪯ 0      for every vertex i,
                T⁻¹QT⁻¹ ⪰ q_min·I,   trace(T⁻¹QT⁻¹) = 4,
                extra(Q̃, Ŷ, basis)                     (optional convex constraints),

    and returns K = Y Q⁻¹. T = diag(d) and r are the scaled basis of the start (Q₀, Y₀)
    (:class:`Basis`); the problem is posed in (Q̃, Ŷ) = (T⁻¹QT⁻¹, YT⁻¹/r). Since
    Y − K_t Q = (K − K_t) Q, the objective is ‖K − K_t‖ in the fixed metric N = Q₀⁻¹ diag(1/|K₀|)
    (exact at Q = Q₀): a target that some Q certifies is mapped to itself. The trace fixes the
    homogeneity of the LMIs (K is invariant under (Q, Y) → c(Q, Y)); q_min keeps Q away from
    singular. A_clQ + QA_clᵀ ⪯ −γQ is A_clᵀP + PA_cl ⪯ −γP with P = Q⁻¹, so γ is the quantity
    :func:`certify` reports as ``margin`` (the decay rate of V = eᵀPe, 1/s), met up to the SDP
    solver's tolerance.

    The problem is built once, with K_t a cvxpy Parameter (DPP), and re-solved for every target.

    Args:
      vertices: (m, 3) μ-vertices of the polytope whose LMIs must hold.
      Q0, Y0: a certified start (fixes the basis and the metric); Q0 (4, 4), Y0 (4,).
      margin: γ > 0, the decay rate [1/s].
      q_min: Q̃ ⪰ q_min·I.
      samples: extra μ samples (n, 3) for :meth:`certify` (e.g. μ(t) of the step).
      solver_opts: CLARABEL settings (default :data:`CLARABEL_OPTS`).
      extra: a hook ``extra(Qt, Yh, basis) -> [constraints]`` adding convex constraints in the
        scaled variables (they must be DPP; they may hold their own cvxpy Parameters).
      polish: refine CLARABEL's answer to the exact optimum by barrier path following
        (:func:`_polish_projection`, docs/method.md §9): the objective is flat in K, so the
        interior-point answer fixes K only to ~1e-4 relative, the polished one to ~1e-8.
        Targets moved by less than :data:`POLISH_BELOW` are not polished. Not with ``extra``.
    """

    def __init__(
        self,
        vertices,
        Q0,
        Y0,
        margin: float = 2e-3,
        q_min: float = 1e-4,
        samples=None,
        solver_opts: dict | None = None,
        extra: ExtraConstraints | None = None,
        polish: bool = False,
    ):
        A_all = vertex_matrices(vertices)
        self.vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        margin = V.number("margin", margin, positive=True)
        q_min = V.number("q_min", q_min, positive=True)
        self.margin, self.q_min = float(margin), float(q_min)
        self.samples = samples
        self._opts = solver_opts
        Q0 = np.asarray(V.matrix("Q0", Q0, 4))
        Y0 = real_array("Y0", Y0, (4,))
        self.K0 = np.linalg.solve(Q0, Y0)
        self.basis = Basis.of(Q0, Y0)
        self._A = A_all
        t0 = time.perf_counter()
        d, r = self.basis
        Qt = cp.Variable((4, 4), symmetric=True, name="Qt")
        Yh = cp.Variable((1, 4), name="Yh")
        kt = cp.Parameter((1, 4), name="kt")  # K_t T / r
        cons = [Qt >> self.q_min * np.eye(4), cp.trace(Qt) == 4.0]
        cons += vertex_lmis(A_all, self.basis, Qt, Yh, decay=self.margin)
        self.has_extra = extra is not None
        if polish and extra is not None:
            raise InputError("polish is for the projection without extra constraints")
        self.polish = bool(polish)
        if extra is not None:
            cons += list(extra(Qt, Yh, self.basis))
        # (Y − K_t Q) N with Y − K_t Q = r (Ŷ − k_t Q̃) T and N = Q0⁻¹ diag(1/|K0|)
        Qt0, _ = self.basis.to_scaled(Q0, Y0)
        N = np.linalg.inv(Qt0) @ np.diag(1.0 / (d * np.abs(self.K0)))
        N *= r
        obj = cp.sum_squares((Yh - kt @ Qt) @ N)
        self._G, self._x0 = N @ N.T, _coords(Qt0, Y0 / d / r)
        At = self.basis.similar(A_all)
        self._F0, self._Fk = _projection_blocks(At, r * B_ERR[:, 0] / d, self.margin, self.q_min)
        self._Qt, self._Yh, self._kt = Qt, Yh, kt
        self._prob = cp.Problem(cp.Minimize(obj), cons)
        self._extra_vars = [v for v in self._prob.variables() if v.id not in (Qt.id, Yh.id)]
        if not self._prob.is_dpp():
            raise InputError("the projection SDP is not DPP (check the extra constraints)")
        self.build_s = time.perf_counter() - t0
        self.n_solves = 0

    def lmi_slack(self, K, Q) -> float:
        """−max_i λ_max(P^{-½}(A_clᵀP + PA_cl + γP)P^{-½}) with P = Q⁻¹ and A_cl = A_i + BK,
        computed in the scaled basis: ≥ 0 iff (Q, KQ) satisfies the projection's vertex LMIs."""
        K = real_array("K", K, (4,))
        Qt, _ = self.basis.to_scaled(Q, np.zeros(4))
        At = self.basis.similar(self._A + B_ERR @ K[None])  # T⁻¹ A_cl T
        L = At @ Qt
        L = L + np.swapaxes(L, -1, -2) + self.margin * Qt
        return float(-np.max(whitened_max_eig(L, Qt)))

    def project(self, K_t, Q=None, force_sdp: bool = False) -> Projection:
        """The argmin of the class docstring for the target gain K_t (4,).

        If a current Q is given and (Q, K_t Q) already satisfies the vertex LMIs, K_t and Q are
        returned without solving (unless ``force_sdp``). With extra constraints the SDP always
        runs: they may hold where the vertex LMIs do not tell (their own variables, a fixed
        scale of Q), so the vertex LMIs alone cannot vouch for the target. Raises
        :class:`LMIInfeasibleError` / :class:`LMISolverError` if the SDP fails.
        """
        K_t = real_array("K_t", K_t, (4,))
        if not np.all(np.isfinite(K_t)):
            raise InputError("the target gain K_t must be finite")
        skip = Q is not None and not force_sdp and not self.has_extra
        if skip and self.lmi_slack(K_t, Q) > 0:
            Q = np.asarray(Q, dtype=np.float64)
            return Projection(
                K=K_t, Q=Q, sdp=False, solve_s=0.0, distance=0.0, status=Status.OPTIMAL
            )
        t0 = time.perf_counter()
        self._kt.value = (K_t * self.basis.d / self.basis.r)[None]
        status, msg = solve(self._prob, self._opts)
        self.n_solves += 1
        solve_s = time.perf_counter() - t0
        if not status.ok or self._Qt.value is None:
            bad = status if not status.ok else Status.SOLVER_ERROR
            bad.raise_for("projection SDP", msg)
        Qn, Yn = self.basis.from_scaled(self._Qt.value, self._Yh.value)
        Kn = np.linalg.solve(Qn, Yn)
        dist = float(np.linalg.norm((Kn - K_t) / self.K0))
        extra = {v.name(): np.array(v.value, dtype=np.float64) for v in self._extra_vars}
        res = Projection(
            K=Kn, Q=Qn, sdp=True, solve_s=solve_s, distance=dist, status=status, extra=extra
        )
        if self.polish:
            res = self.refine(K_t, res)
            res = res._replace(solve_s=time.perf_counter() - t0)
        return res

    def refine(self, K_t, p: Projection) -> Projection:
        """``p`` (an answer of this projector's SDP for the target K_t) refined to the exact
        optimum by :func:`_polish_projection`; ``p`` itself if it moved the target by less
        than :data:`POLISH_BELOW`, if no strictly feasible start is found or if the refinement
        does not lower the objective. Not with extra constraints."""
        if self.has_extra:
            raise InputError("refine is for the projection without extra constraints")
        K_t = real_array("K_t", K_t, (4,))
        if p.distance <= POLISH_BELOW:
            return p
        d, r = self.basis
        J, e0 = _projection_objective(K_t * d / r)
        x_c = _coords(*self.basis.to_scaled(p.Q, p.K @ p.Q))
        x = _polish_projection(self._F0, self._Fk, J, e0, self._G, x_c, self._x0)
        return p if x is None else self._answer(K_t, x, p.status, p.extra, p.solve_s)

    def _answer(self, K_t, x, status: Status, extra=None, solve_s: float = 0.0) -> Projection:
        """The :class:`Projection` of the point x (13,) of :func:`_coords`."""
        Q, Y = self.basis.from_scaled(np.eye(4) + np.tensordot(x[:9], _S9, 1), x[9:])
        K = np.linalg.solve(Q, Y)
        dist = float(np.linalg.norm((K - K_t) / self.K0))
        return Projection(
            K=K, Q=Q, sdp=True, solve_s=solve_s, distance=dist, status=status, extra=extra
        )

    def certify(self, K, Q) -> Certificate:
        """Independent certificate (numpy) of K with P = Q⁻¹: :func:`certify` on the vertices
        and the samples."""
        return certify(K, self.vertices, self.samples, Q=Q)


# ----------------------------------------------------------------------------------------------
# The same projection by working set (docs/method.md §6)


class ActiveSetProjector:
    """``Projector`` on a working set of vertices per target, grown until every vertex LMI
    holds.

    Same interface as ``Projector`` (``project``, ``certify``, ``lmi_slack``, ``margin``,
    ``build_s``, ``n_solves``), so it can stand in for it (e.g. in ``jaxacro.refine.refine``).
    The problem is the projector's (same start (Q0, Y0), hence the same basis and metric),
    in the coordinates x (13,) of its polish (``_projection_blocks``: the trace of Q̃ fixed,
    one 4×4 LMI block per vertex and Q̃ ⪰ q_min·I) and handed to CLARABEL directly
    (``conic_solve``), with the blocks of the working set only. Each target starts from its own
    working set: the ``n_seed`` vertices with the largest residual at (K_t, Q) for the last
    answer's Q (the LMIs the target comes closest to breaking), the last answer's nearly
    active vertices (r_i > −``near``) and those of the last answer that moved its target (on
    the boundary of the feasible set, where the next moved target usually lands). Violated
    vertices join it (the ``add`` worst per round) until the answer satisfies every vertex LMI
    (numpy check, ``vertex_residuals``): then it is an optimum of the full projection (the same
    one: the polished answers of the full and the working-set problems agree to ~1e-8 in K).

    Args:
      vertices, Q0, Y0: as ``Projector``; keywords margin, q_min, samples, solver_opts as
        there; ``polish`` (default True): once W holds for CLARABEL's answer, it is refined to
        the exact optimum on W (``_polish_projection``, docs/method.md §9) and checked again,
        so that the polished full projector's answer is reproduced far below CLARABEL's
        accuracy in K. Targets moved by less than ``POLISH_BELOW`` are not polished.
      seed: the first target's extra indices (default none); n_seed, near: see above.
      add, tol: as ``by_active_set``.
      every_vertex: solve on all vertices every time (the full projection on this same path,
        the fair reference for the working set).
    """

    def __init__(
        self,
        vertices,
        Q0,
        Y0,
        *,
        margin: float | None = None,
        q_min: float | None = None,
        samples=None,
        solver_opts: dict | None = None,
        polish: bool = True,
        seed=None,
        n_seed: int = 12,
        near: float = 1e-3,
        add: int = 8,
        tol: float = activeset.DEFAULT_TOL,
        every_vertex: bool = False,
    ):
        t0 = time.perf_counter()
        defaults = inspect.signature(Projector).parameters
        margin = defaults["margin"].default if margin is None else margin
        q_min = defaults["q_min"].default if q_min is None else q_min
        self.margin = V.number("margin", margin, positive=True)
        self.q_min = V.number("q_min", q_min, positive=True)
        self.vertices = activeset.vertex_array(vertices)
        self.Q0 = np.asarray(V.matrix("Q0", Q0, 4))
        self.Y0 = np.asarray(V.vector("Y0", Y0, 4))
        self.samples, self._opts, self.polish = samples, solver_opts, V.flag("polish", polish)
        self.n_seed, self.add = V.count("n_seed", n_seed), V.count("add", add)
        self.near, self.tol = V.number("near", near, nonneg=True), V.number("tol", tol, nonneg=True)
        self.every_vertex = V.flag("every_vertex", every_vertex)
        self.basis = Basis.of(self.Q0, self.Y0)
        d, r = self.basis
        self.K0 = np.linalg.solve(self.Q0, self.Y0)
        self._A = error_matrices(self.vertices)
        self._F0, self._Fk = _projection_blocks(
            self.basis.similar(self._A), r * B_ERR[:, 0] / d, self.margin, self.q_min
        )
        Qt0, _ = self.basis.to_scaled(self.Q0, self.Y0)
        N = np.linalg.inv(Qt0) @ np.diag(1.0 / (d * np.abs(self.K0))) * r
        self._N, self._G, self._x0 = N, N @ N.T, _coords(Qt0, self.Y0 / d / r)
        m = self.vertices.shape[0]
        if seed is None:
            self.active = np.arange(m) if self.every_vertex else np.zeros(0, dtype=int)
        else:
            self.active = activeset.working_set(seed, m)
        self._r_last = np.zeros(m)  # the seed counts as nearly active for the first target
        self._Q_last = self.Q0
        self._boundary = np.zeros(0, dtype=int)  # nearly active at the last moved answer
        self.history: list = []
        self.n_solves = 0
        self.build_s = time.perf_counter() - t0

    @property
    def n_subprojectors(self) -> int:
        """Compiled sub-problems: none (the blocks of each working set are assembled in numpy)."""
        return 0

    def residuals(self, K, Q) -> np.ndarray:
        """``vertex_residuals`` of the projector's LMI at (Q, KQ), every vertex."""
        K = np.asarray(V.vector("K", K, 4))
        Q = np.asarray(V.matrix("Q", Q, 4))
        return activeset.matrix_residuals(Q, K @ Q, self._A, None, self.margin)

    def objective(self, K_t, K, Q) -> float:
        """The projection's objective ‖(Y − K_t Q) N‖²_F at (K, Q), Y = KQ, in the metric N of
        ``Projector`` (N = Q̃₀⁻¹ diag(1/(d|K₀|)) r in its scaled basis): the quantity both
        the full and the working-set projections minimise."""
        b = self.basis
        Qt, Yh = b.to_scaled(np.asarray(Q), np.asarray(K, dtype=np.float64).reshape(4) @ Q)
        kt = np.asarray(K_t, dtype=np.float64).reshape(4) * b.d / b.r
        e = Yh - kt @ Qt
        return float(e @ self._G @ e)

    def lmi_slack(self, K, Q) -> float:
        """As ``Projector.lmi_slack`` over every vertex: ≥ 0 iff all vertex LMIs hold."""
        return float(-np.max(self.residuals(K, Q)))

    def certify(self, K, Q) -> Certificate:
        """``certify`` of K with P = Q⁻¹ on every vertex and the samples."""
        return certify(K, self.vertices, self.samples, Q=Q)

    def _answer(self, K_t, x, status, solve_s: float = 0.0) -> Projection:
        Q, Y = self.basis.from_scaled(np.eye(4) + np.tensordot(x[:9], _S9, 1), x[9:])
        K = np.linalg.solve(Q, Y)
        dist = float(np.linalg.norm((K - K_t) / self.K0))
        return Projection(
            K=K, Q=Q, sdp=True, solve_s=solve_s, distance=dist, status=status, extra={}
        )

    def _seed(self, K_t) -> np.ndarray:
        """The target's first working set (class docstring)."""
        if self.every_vertex:
            return np.arange(self.vertices.shape[0])
        r = self.residuals(K_t, self._Q_last)
        near = self.active[self._r_last[self.active] > -self.near]
        seed = np.union1d(np.argsort(r)[::-1][: self.n_seed], near)
        return np.union1d(seed, self._boundary).astype(int)

    def project(self, K_t, Q=None, force_sdp: bool = False) -> Projection:
        """``Projector.project`` for all vertices, solved on the working set; solve_s is
        the wall time of the rounds (assembly, CLARABEL, checks, polish)."""
        K_t = np.asarray(V.vector("K_t", K_t, 4))
        if not np.all(np.isfinite(K_t)):
            raise InputError("the target gain K_t must be finite")
        if Q is not None and not force_sdp and self.lmi_slack(K_t, Q) > 0:
            return Projection(
                K=K_t,
                Q=np.asarray(Q, dtype=np.float64),
                sdp=False,
                solve_s=0.0,
                distance=0.0,
                status=Status.OPTIMAL,
            )
        t0 = time.perf_counter()
        d, r = self.basis
        J, e0 = _projection_objective(K_t * d / r)
        # f = uᵀu with u = Nᵀ(e0 + Jx) as 4 more variables (not expanded: its constant term
        # dwarfs the optimum, and the solver's relative gap would be that of the constant)
        P = np.diag(np.r_[np.zeros(13), 2.0 * np.ones(4)])
        c, eq = np.zeros(17), (np.c_[-self._N.T @ J, np.eye(4)], self._N.T @ e0)
        W = self._seed(K_t)
        sizes = []
        while True:
            blocks = np.append(W, self._F0.shape[0] - 1)  # and the block Q̃ ⪰ q_min I
            F0, Fk = self._F0[blocks], self._Fk[blocks]
            sol = activeset.conic_solve(c, [(F0, Fk)], P=P, eq=eq, solver_opts=self._opts)
            self.n_solves += 1
            sizes.append(int(W.size))
            if not sol.status.ok:
                sol.status.raise_for("projection SDP", f"(CLARABEL: {sol.detail})")
            res = self._answer(K_t, sol.x[:13], sol.status)
            viol, rr = self._violated(res, W)
            if viol.size == 0 and self.polish and res.distance > POLISH_BELOW:
                x = _polish_projection(F0, Fk, J, e0, self._G, sol.x[:13], self._x0)
                if x is not None:
                    res = self._answer(K_t, x, sol.status)
                    viol, rr = self._violated(res, W)
            if viol.size == 0:
                break
            W = np.union1d(W, viol[: self.add])
        self.active, self._r_last, self._Q_last = W, rr, res.Q
        if res.distance > POLISH_BELOW:
            self._boundary = W[rr[W] > -self.near]
        self.history.append(tuple(sizes))
        return res._replace(solve_s=time.perf_counter() - t0)

    def _violated(self, res: Projection, W) -> tuple[np.ndarray, np.ndarray]:
        """The vertices outside W whose LMI the answer violates, the most violated first, and
        the residuals of all vertices."""
        r = self.residuals(res.K, res.Q)
        viol = np.flatnonzero(r > self.tol)
        viol = viol[~np.isin(viol, W)]
        return viol[np.argsort(r[viol])[::-1]], r
