"""Polytopes in μ-space around the sampled error-dynamics parameters μ(t); docs/method.md §5.

The LMI designs of :mod:`jaxacro.lmi` need a finite list of vertices whose convex hull contains
every μ(t) of the reference step. Three constructions of the paper:

- :func:`box`   — the axis-aligned bounding box of the samples (8 vertices; paper Fig. 3);
- :func:`prism` — the two box corners at the ends of the curve plus a square around μ(T/2) in
  the plane μ2 = μ2(T/2) (6 vertices; paper Fig. 4). The paper sized the square by hand; by
  default its half-width is the smallest for which every sample lies in the polytope
  (bisection), or it is given (``half_width``; the paper's hand-sized square is
  :data:`PAPER_PRISM_HALF_WIDTH`);
- :func:`hull`  — the convex hull of N equidistant samples (paper Fig. 11, N = 279).

All functions take numpy arrays ``mu_samples`` of shape (n, 3) (from
``jaxacro.reference.mu_samples``) and return a :class:`Polytope` (immutable).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from . import validate as V
from .errors import PolytopeError

__all__ = [
    "PAPER_PRISM_HALF_WIDTH",
    "Polytope",
    "box",
    "prism",
    "hull",
    "contains",
    "PolytopeError",
]

PAPER_PRISM_HALF_WIDTH = 0.31
"""The paper's hand-sized prism square, as a box-normalised half-width (docs/method.md §5).

Identified from the paper's Table 1: with it the H2 design on the prism reproduces the paper's
H2-prism gain to about 0.1%. At the default parameters this square leaves 206 of the 279 samples
of μ(t) outside the prism."""


@dataclasses.dataclass(frozen=True)
class Polytope:
    """A polytope in μ-space given by its vertices.

    Attributes:
      name: "box", "prism" or "hull".
      vertices: (m, 3) vertices (μ1, μ2, μ3).
      n_facets: number of facets (distinct supporting planes; coplanar triangles merged).
      half_width: the square half-width (prism only), else None.
      n_samples: number of samples it was built from.
    """

    name: str
    vertices: np.ndarray
    n_facets: int
    half_width: float | None = None
    n_samples: int = 0

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])


def _check_samples(mu_samples, name: str = "mu_samples") -> np.ndarray:
    what = "a finite real array of shape (n ≥ 4, 3)"
    m = np.asarray(V.batch(name, mu_samples, 3, what=what, error=PolytopeError))
    if m.shape[0] < 4:
        raise PolytopeError(f"{name} must be {what}, got {V.show(mu_samples)}")
    return m


def _check_full_rank(m: np.ndarray, what: str, rtol: float = 1e-9) -> None:
    """PolytopeError unless the samples span 3-D (not collinear, not coplanar)."""
    s = np.linalg.svd(m - m.mean(axis=0), compute_uv=False)
    rank = int(np.sum(s > rtol * max(float(s[0]), np.finfo(float).tiny)))
    if rank < 3:
        kind = {0: "all equal", 1: "collinear", 2: "coplanar"}[rank]
        raise PolytopeError(f"mu_samples are {kind}: no 3-D {what} around them")


def _n_facets(h: ConvexHull, rtol: float = 1e-9) -> int:
    """Distinct supporting planes of a qhull hull (merges coplanar triangles)."""
    eq = h.equations / np.linalg.norm(h.equations[:, :3], axis=1, keepdims=True)
    scale = max(1.0, float(np.max(np.abs(h.points))))
    key = np.round(eq / (rtol * scale * 1e3), 0)
    return int(np.unique(key, axis=0).shape[0])


def contains(vertices, points, rtol: float = 1e-10) -> np.ndarray:
    """Whether each point lies in conv(vertices) (boundary included, relative tolerance rtol).

    Uses the facet inequalities of the qhull hull of the vertices. Args: vertices (m, 3),
    points (n, 3). Returns a bool array (n,).
    """
    v = _check_samples(vertices, "vertices")
    p = np.atleast_2d(V.array("points", points, error=PolytopeError))
    if p.ndim != 2 or p.shape[1] != 3:
        raise PolytopeError(f"points must have shape (3,) or (n, 3), got {V.show(points)}")
    rtol = V.number("rtol", rtol, nonneg=True, error=PolytopeError)
    try:
        h = ConvexHull(v)
    except QhullError as err:
        raise PolytopeError(f"vertices span no 3-D hull: {err}") from None
    eq = h.equations  # unit outward normals n·x + c <= 0 inside
    scale = max(1.0, float(np.max(np.abs(v))))
    return np.all(p @ eq[:, :3].T + eq[:, 3] <= rtol * scale, axis=1)


def box(mu_samples) -> Polytope:
    """Axis-aligned bounding box of the samples: 8 vertices (docs/method.md §5, paper Fig. 3)."""
    m = _check_samples(mu_samples)
    lo, hi = m.min(axis=0), m.max(axis=0)
    if np.any(hi - lo <= 0):
        raise PolytopeError("samples are degenerate (zero extent along some μ axis)")
    v = np.array([[b[i] for i, b in enumerate(c)] for c in itertools.product((lo, hi), repeat=3)])
    return Polytope(name="box", vertices=v, n_facets=6, half_width=None, n_samples=m.shape[0])


def _prism_vertices(m: np.ndarray, h: float, normalised: bool) -> np.ndarray:
    lo, hi = m.min(axis=0), m.max(axis=0)
    w = 0.5 * (hi - lo) if normalised else np.ones(3)
    ends = []
    for p in (m[0], m[-1]):
        # the box corner nearest to the end sample of the curve
        ends.append(np.where(np.abs(p - lo) <= np.abs(p - hi), lo, hi))
    n = m.shape[0]
    c = m[(n - 1) // 2] if n % 2 else 0.5 * (m[n // 2 - 1] + m[n // 2])  # μ(T/2)
    sq = [c + h * np.array([s1 * w[0], 0.0, s3 * w[2]]) for s1 in (-1, 1) for s3 in (-1, 1)]
    return np.array(ends + sq)


def prism(
    mu_samples,
    normalised: bool = True,
    rel_tol: float = 1e-9,
    max_iter: int = 200,
    half_width: float | None = None,
) -> Polytope:
    """The paper's prism: 6 vertices, square half-width found by bisection or given (Fig. 4).

    Vertices: the two box corners nearest to μ(0) and μ(T), and the corners of a square around
    μ(T/2) in the plane μ2 = μ2(T/2), edges parallel to the μ1 and μ3 axes.

    The square is taken in box-normalised coordinates: with ``normalised=True`` (default) the
    square is a square in box-normalised coordinates (μ_j − c_j)/w_j, w_j the box half-extents,
    i.e. its corners are μ(T/2) + h·(±w1, 0, ±w3). A square in raw μ units (``normalised=False``)
    must reach |μ1| ≈ 2 near the ends of the curve, hence also |μ3| ≈ 2 — ten times the μ3 range —
    and then contains points with μ1μ3 + μ2 = 0 where (A, B) loses controllability with an
    unstable mode (μ1 > 0): every LMI design on it is infeasible (paper (52)).

    Containment is monotone in h (the squares are nested), so the smallest h for which every
    sample is contained is found by bisection with :func:`contains`; the returned h is the upper
    end of the final bracket, so every sample is contained. ``half_width`` is h (in units of the
    box half-extents when normalised).

    With ``half_width`` = h given, the square has that half-width and no containment is
    required: samples may lie outside (e.g. the paper's hand-sized square,
    :data:`PAPER_PRISM_HALF_WIDTH`); check them with :func:`contains`.
    """
    m = _check_samples(mu_samples)
    V.flag("normalised", normalised)
    rel_tol = V.number("rel_tol", rel_tol, positive=True, error=PolytopeError)
    max_iter = V.count("max_iter", max_iter, error=PolytopeError)
    _check_full_rank(m, "prism")
    if half_width is not None:
        h = V.number("half_width", half_width, positive=True, error=PolytopeError)
        v = _prism_vertices(m, h, normalised)
        try:
            n_facets = _n_facets(ConvexHull(v))
        except QhullError as err:
            raise PolytopeError(f"degenerate prism: {err}") from None
        return Polytope(
            name="prism", vertices=v, n_facets=n_facets, half_width=h, n_samples=m.shape[0]
        )
    span = 1.0 if normalised else float(np.max(m.max(axis=0) - m.min(axis=0)))

    def ok(h):
        try:
            return bool(np.all(contains(_prism_vertices(m, h, normalised), m)))
        except (QhullError, PolytopeError):
            return False

    hi = span
    while not ok(hi):
        hi *= 2.0
        if hi > 1e6 * span:
            raise PolytopeError("no square half-width makes the prism contain every sample")
    lo = 0.0
    for _ in range(max_iter):
        if hi - lo <= rel_tol * hi:
            break
        mid = 0.5 * (lo + hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
    v = _prism_vertices(m, hi, normalised)
    return Polytope(
        name="prism",
        vertices=v,
        n_facets=_n_facets(ConvexHull(v)),
        half_width=float(hi),
        n_samples=m.shape[0],
    )


def hull(mu_samples) -> Polytope:
    """Convex hull of the samples (scipy/qhull): vertices and facet count (docs/method.md §5)."""
    m = _check_samples(mu_samples)
    _check_full_rank(m, "hull")
    try:
        h = ConvexHull(m)
    except QhullError as err:
        raise PolytopeError(f"convex hull failed: {err}") from None
    return Polytope(
        name="hull",
        vertices=m[np.sort(h.vertices)],
        n_facets=_n_facets(h),
        half_width=None,
        n_samples=m.shape[0],
    )
