"""The package's exceptions, in one hierarchy (python-control's ``exception.py`` is the pattern).

Every error jaxacro raises on purpose derives from :class:`JaxacroError`, so a command-line
script can catch the package's errors (and only those) and print one line. Errors about bad input
also derive from ``ValueError``, so ``except ValueError`` keeps working for callers that used it.

    JaxacroError
    ├── InputError (ValueError)          a bad argument, parameter set or file
    │   ├── PolytopeError                degenerate or malformed μ samples / vertices
    │   └── ReferenceStepError           the requested reference step cannot be built
    └── SolverError (RuntimeError)       a numerical method did not deliver
        └── LMIError                     the LMI layer
            ├── LMIInfeasibleError       no common quadratic Lyapunov function with the margin
            └── LMISolverError           the SDP solver failed or returned nothing usable

Solver outcomes are one enum, :class:`Status` (diffrax's ``RESULTS`` is the pattern): each member
is its string value (so it compares and serialises as before, ``Status.INFEASIBLE ==
"infeasible"``) and carries a message that says what to do about it.
"""

from __future__ import annotations

import enum

__all__ = [
    "Status",
    "JaxacroError",
    "InputError",
    "PolytopeError",
    "ReferenceStepError",
    "SolverError",
    "LMIError",
    "LMIInfeasibleError",
    "LMISolverError",
    "require_certified",
    "check_status",
]


class JaxacroError(Exception):
    """Base class of every error jaxacro raises on purpose."""


class InputError(JaxacroError, ValueError):
    """A bad argument, parameter set or input file; the message names it."""


class PolytopeError(InputError):
    """Degenerate or malformed μ samples or polytope vertices."""


class ReferenceStepError(InputError):
    """The requested reference step cannot be built (bad a or T, singular start, no convergence)."""


class SolverError(JaxacroError, RuntimeError):
    """A numerical method (Newton, an SDP, a root finder) did not deliver a usable answer."""


class LMIError(SolverError):
    """Base class of the LMI layer's errors."""


class LMIInfeasibleError(LMIError):
    """The LMI problem is infeasible (no common quadratic Lyapunov function with this margin)."""


class LMISolverError(LMIError):
    """The solver failed or returned no usable solution."""


class Status(enum.StrEnum):
    """Outcome of a solve (an LMI design, a projection, a Lyapunov search) or of a certificate.

    Solves end ``optimal``, ``optimal_inaccurate``, ``infeasible`` or ``solver_error``;
    certificates end ``certified``, ``infeasible``, ``solver_error`` or ``check_failed`` (the
    solver returned a point that the independent numpy check refused); a validated proof on the
    walker's step map (``walking.proof``) ends ``proved``, ``numerical``, ``failed`` or
    ``infeasible``.

    A ``str``: ``Status.OPTIMAL == "optimal"``, ``json.dumps`` writes the value. ``.ok`` says
    whether the solver returned a usable point, ``.message`` what to do when it did not, and
    ``.error`` the exception class that :meth:`raise_for` raises.
    """

    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    INFEASIBLE = "infeasible"
    SOLVER_ERROR = "solver_error"
    CERTIFIED = "certified"
    CHECK_FAILED = "check_failed"
    PROVED = "proved"
    NUMERICAL = "numerical"
    FAILED = "failed"

    @property
    def ok(self) -> bool:
        """The solver returned a point, or a certificate holds (the independent check decides)."""
        return self in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE, Status.CERTIFIED, Status.PROVED)

    @property
    def message(self) -> str:
        """What the status means and what to try next."""
        return _STATUS_MESSAGES[self]

    @property
    def error(self) -> type[LMIError]:
        """The exception for this outcome (``LMIInfeasibleError`` or ``LMISolverError``)."""
        return LMIInfeasibleError if self is Status.INFEASIBLE else LMISolverError

    @classmethod
    def of_outcome(cls, status: Status) -> Status:
        """The certificate status of a failed solve: ``infeasible`` stays, anything else is
        ``solver_error``."""
        return cls.INFEASIBLE if status is cls.INFEASIBLE else cls.SOLVER_ERROR

    @classmethod
    def of_check(cls, certified: bool) -> Status:
        """The status of an independent numpy check (no solver): ``certified`` or
        ``check_failed``."""
        return cls.CERTIFIED if certified else cls.CHECK_FAILED

    def raise_for(self, what: str, detail: str = "") -> None:
        """Raise :attr:`error` with "WHAT: status. detail message" unless :attr:`ok`."""
        if not self.ok:
            extra = f" {detail}" if detail else ""
            raise self.error(f"{what}: {self.value}.{extra} {self.message}")


def require_certified(record, what: str, detail: str | None = None):
    """``record`` if ``record.certified``, else raise its status's error (:meth:`Status.raise_for`)
    with "WHAT: status. DETAIL" (DETAIL: ``record.message`` unless given): the ``.require()`` of
    every certificate type."""
    if not record.certified:
        record.status.raise_for(what, record.message if detail is None else detail)
    return record


check_status = property(
    lambda record: Status.of_check(record.certified),
    doc=":class:`Status` ``CERTIFIED`` or ``CHECK_FAILED`` (an independent check: no solver).",
)
"""The ``status`` of every check record (``status = check_status`` in its class body)."""


_STATUS_MESSAGES = {
    Status.OPTIMAL: "Solved to the requested tolerances.",
    Status.OPTIMAL_INACCURATE: (
        "The solver stopped near, not at, its tolerances; the point is returned and the "
        "independent certificate (lmi.certify) decides whether it holds — check it."
    ),
    Status.INFEASIBLE: (
        "No common quadratic Lyapunov function satisfies the vertex LMIs with this margin: try "
        "a smaller polytope (a tighter prism or the hull of fewer samples), a smaller margin, "
        "and check that every vertex is controllable (mu1*mu3 + mu2 != 0)."
    ),
    Status.SOLVER_ERROR: (
        "The SDP solver failed or returned nothing usable: try increasing max_iter in "
        "solver_opts (lmi.CLARABEL_OPTS), loosening tol_feas / tol_gap_*, or rescaling the "
        "problem (a reference solution closer to the answer)."
    ),
    Status.CERTIFIED: "The certificate holds: the independent numpy check confirmed it.",
    Status.CHECK_FAILED: (
        "The solver returned a point but the independent numpy check refused it: the point "
        "sits at the edge of the LMI set; try a small margin or a tighter solver tolerance."
    ),
    Status.PROVED: (
        "The region is proved invariant and contracting for the real step map: every part of "
        "the argument is validated (walking.proof, docs/validated.md §6)."
    ),
    Status.NUMERICAL: (
        "The region contracts in the computation, but some part of the argument is not "
        "validated: see the proof's assumptions."
    ),
    Status.FAILED: (
        "A validated check did not close (see the proof's message): try a smaller region or "
        "a rounder P."
    ),
}
