"""The design registry: name → (polytope construction, LMI, options), one row per design.

docs/method.md §5–§6. Every experiment, the benchmark and the tests take their gains from here
(:func:`build`, :func:`gain`), so that "h2-prism" means one thing everywhere. A row says which
polytope around the samples of μ(t) is built (:data:`POLYTOPES`) and which LMI is solved on its
vertices with which options (:data:`LMIS`):

========================  ===========  ==============================  =============================
name                      polytope     LMI                             what it is
========================  ===========  ==============================  =============================
box                       box          quadratic, feasibility          paper Table 1
prism                     prism        quadratic, feasibility          paper Table 1 (auto-sized)
h2-box                    box          H2                              paper Table 1
h2-prism                  prism        H2                              paper Table 1 (auto-sized)
h2-sampling               hull         H2                              paper Table 1
box-min-norm              box          quadratic, min ‖Y‖              deterministic variant
prism-min-norm            prism        quadratic, min ‖Y‖              deterministic variant
prism-paper               prism-paper  quadratic, feasibility          the paper's hand-sized prism
h2-prism-paper            prism-paper  H2                              the paper's hand-sized prism
========================  ===========  ==============================  =============================

"prism" is the prism whose square is the smallest containing every sample (bisection,
:func:`jaxacro.polytopes.prism`); "prism-paper" the same construction with the square's
box-normalised half-width fixed at :data:`jaxacro.polytopes.PAPER_PRISM_HALF_WIDTH` = 0.31, the
paper's hand-sized square (many samples lie outside it: check the gain on the hull too).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np

from . import lmi, polytopes
from . import reference as R
from . import validate as V
from .errors import InputError, Status, require_certified
from .model import Params

__all__ = [
    "Design",
    "Built",
    "REGISTRY",
    "PAPER_DESIGNS",
    "POLYTOPES",
    "LMIS",
    "N_SAMPLES",
    "names",
    "get",
    "polytope",
    "solve",
    "build",
    "build_all",
    "gain",
    "gains",
]

N_SAMPLES = 279
"""Samples of μ(t) the polytopes are built from (the paper's N; docs/method.md §5)."""

POLYTOPES: dict[str, Callable[[np.ndarray], polytopes.Polytope]] = {
    "box": polytopes.box,
    "prism": polytopes.prism,
    "prism-paper": functools.partial(polytopes.prism, half_width=polytopes.PAPER_PRISM_HALF_WIDTH),
    "hull": polytopes.hull,
}
"""Polytope constructions by name: mu_samples (n, 3) → :class:`jaxacro.polytopes.Polytope`."""

LMIS: dict[str, Callable[..., lmi.LMIResult]] = {
    "quadratic": lmi.quadratic_stabilisation,
    "h2": lmi.h2,
}
"""LMI designs by name: (vertices (m, 3), **options) → :class:`jaxacro.lmi.LMIResult`."""


class Design(NamedTuple):
    """One row of the registry (hashable).

    name: the design's name; polytope: a key of :data:`POLYTOPES`; lmi: a key of :data:`LMIS`;
    options: keyword options of the LMI, as (key, value) pairs; paper: one of the paper's five
    Table 1 designs; summary: one line for tables.
    """

    name: str
    polytope: str
    lmi: str
    options: tuple = ()
    paper: bool = False
    summary: str = ""


_FEAS = (("objective", "feasibility"),)
_MIN_NORM = (("objective", "min_norm"),)

_ROWS = (
    # name, polytope, lmi, options, paper, summary
    ("box", "box", "quadratic", _FEAS, True, "quadratic stabilisation on the box"),
    ("prism", "prism", "quadratic", _FEAS, True, "quadratic stabilisation, prism"),
    ("h2-box", "box", "h2", (), True, "H2 on the box"),
    ("h2-prism", "prism", "h2", (), True, "H2 on the prism"),
    ("h2-sampling", "hull", "h2", (), True, "H2 on the hull of the samples"),
    ("box-min-norm", "box", "quadratic", _MIN_NORM, False, "min ‖Y‖ on the box"),
    ("prism-min-norm", "prism", "quadratic", _MIN_NORM, False, "min ‖Y‖, prism"),
    (
        "prism-paper",
        "prism-paper",
        "quadratic",
        _FEAS,
        False,
        "quadratic stabilisation on the paper's hand-sized prism",
    ),
    ("h2-prism-paper", "prism-paper", "h2", (), False, "H2 on the paper's prism"),
)

REGISTRY: dict[str, Design] = {
    row[0]: Design(**dict(zip(Design._fields, row, strict=True))) for row in _ROWS
}
"""Every design by name, in table order."""

PAPER_DESIGNS = tuple(n for n, d in REGISTRY.items() if d.paper)
"""The paper's five Table 1 designs: box, prism, h2-box, h2-prism, h2-sampling."""


class Built(NamedTuple):
    """A design built for one set of μ samples.

    design: the registry row; polytope: the polytope it was solved on; result: the
    :class:`jaxacro.lmi.LMIResult`; certificate: :func:`jaxacro.lmi.certify` of the gain with
    P = Q⁻¹ at the polytope's vertices and every sample (None when no gain was found).
    """

    design: Design
    polytope: polytopes.Polytope
    result: lmi.LMIResult
    certificate: lmi.Certificate | None

    @property
    def K(self) -> np.ndarray | None:
        return self.result.K

    @property
    def status(self) -> Status:
        """``CERTIFIED`` if the independent certificate holds, ``CHECK_FAILED`` if a gain failed
        it, else the design's (infeasible or solver_error)."""
        if self.certificate is None:
            return Status.of_outcome(self.result.status)
        return self.certificate.status

    @property
    def certified(self) -> bool:
        """A gain was found and :func:`jaxacro.lmi.certify` confirms it."""
        return self.status is Status.CERTIFIED

    def require(self) -> Built:
        """Return self if certified, else raise the status's error."""
        return require_certified(self, f"design {self.design.name}", self.result.message)


def names(paper_only: bool = False) -> tuple[str, ...]:
    """The registered names, in table order (only the paper's five if ``paper_only``)."""
    return PAPER_DESIGNS if paper_only else tuple(REGISTRY)


def get(name: str) -> Design:
    """The registry row of ``name``; InputError naming the known designs if there is none."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise InputError(
            f"unknown design {name!r}; expected one of {', '.join(REGISTRY)}"
        ) from None


def polytope(kind: str, mu_samples) -> polytopes.Polytope:
    """The polytope ``kind`` (a key of :data:`POLYTOPES`) around the samples (n, 3)."""
    if not isinstance(kind, str) or kind not in POLYTOPES:
        raise InputError(f"unknown polytope {kind!r}; expected one of {', '.join(POLYTOPES)}")
    return POLYTOPES[kind](mu_samples)


def solve(name: str, vertices) -> lmi.LMIResult:
    """The LMI of design ``name`` on the given vertices (m, 3)."""
    d = get(name)
    return LMIS[d.lmi](vertices, **dict(d.options))


def build(name: str, mu_samples, polys: dict | None = None) -> Built:
    """Design ``name`` for the samples (n, 3): polytope, LMI, certificate (vertices + samples).

    ``polys`` (a dict, filled on the way) shares the polytopes between designs.
    """
    d = get(name)
    mu = V.batch("mu_samples", mu_samples, 3)
    polys = {} if polys is None else polys
    if d.polytope not in polys:
        polys[d.polytope] = polytope(d.polytope, mu)
    poly = polys[d.polytope]
    res = solve(name, poly.vertices)
    cert = lmi.certify(res.K, poly.vertices, mu, Q=res.Q) if res.ok else None
    return Built(d, poly, res, cert)


def build_all(names_: Iterable[str], mu_samples) -> dict[str, Built]:
    """:func:`build` for several designs, sharing their polytopes; name → :class:`Built`."""
    if isinstance(names_, str):
        raise InputError(f"names_ must be an iterable of design names, not the string {names_!r}")
    polys: dict = {}
    return {n: build(n, mu_samples, polys) for n in names_}


def _samples(ref_or_params: R.Reference | Params, n_samples: int) -> np.ndarray:
    ref = ref_or_params
    if isinstance(ref, Params):
        ref = R.pseudo_passive_step(ref)
    V.instance("ref_or_params", ref, (R.Reference, Params))
    return R.mu_samples(ref, V.count("n_samples", n_samples, lo=2))[1]


def gains(
    names_: Iterable[str], ref_or_params: R.Reference | Params, n_samples: int = N_SAMPLES
) -> dict[str, np.ndarray]:
    """name → gain K (4,) (u = K e) for the default step of these parameters (or this step).

    Raises LMIInfeasibleError / LMISolverError when a design finds no gain.
    """
    if isinstance(names_, str):
        raise InputError(f"names_ must be an iterable of design names, not the string {names_!r}")
    mu = _samples(ref_or_params, n_samples)
    built = build_all(list(names_), mu)
    return {n: np.asarray(b.result.require().K, dtype=float) for n, b in built.items()}


def gain(name: str, ref_or_params: R.Reference | Params, n_samples: int = N_SAMPLES):
    """The gain K (4,) of one design; see :func:`gains`."""
    return gains([name], ref_or_params, n_samples)[name]
