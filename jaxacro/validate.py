"""The validation layer of the public API: one ``require``-style helper for each kind of argument.

Every public function and type of jaxacro checks its arguments here, at the Python boundary,
before any compiled kernel runs (docs/errors.md):

    number(name, v, positive=True)    a real scalar: Python, numpy or JAX, or a 0-d array
    count(name, v, lo=1)              an integer (Python, numpy, 0-d integer array) ≥ lo
    array(name, v, shape)             a real array (lists accepted), of that shape, finite
    vector(name, v, n) / batch(name, v, last=4) / matrix(name, v, n)
    instance(name, v, cls)            the right kind of object (a Walker, not a Params)
    choice(name, v, options) / flag(name, v)
    gain(K) / mu_vertices(v) / error_map(J) / pd_matrix(name, P) / decay_rate(r) / region_radius(r)
                                      the certificates' arguments (lmi, satcert, walking.certify)

Rules, the same everywhere:

* Numbers are numbers: strings, bytes, None, booleans and other objects are refused (a bool is
  an ``int`` to Python, never to jaxacro). Complex values are refused.
* float32 (and integer) arrays are converted to float64, the package's precision; a scalar is
  returned as a Python ``float`` (``int`` for counts).
* Traced values (``jax.core.Tracer``: under ``jax.jit``, ``vmap``, ``grad``) are returned
  unchanged after the checks that need no value (shape, dtype kind): the layer never forces a
  concrete value, so jit, vmap and grad keep working, and nothing runs inside compiled code.
* Every refusal is an :class:`~jaxacro.errors.InputError` (a ``ValueError``) whose message names
  the argument, shows the value and says what is allowed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError

__all__ = [
    "traced",
    "show",
    "number",
    "count",
    "array",
    "vector",
    "batch",
    "matrix",
    "instance",
    "choice",
    "flag",
    "gain",
    "mu_vertices",
    "error_map",
    "pd_matrix",
    "decay_rate",
    "region_radius",
]

_SCALAR_TYPES = (int, float, np.integer, np.floating)


def traced(v) -> bool:
    """Whether v is a JAX tracer (an argument of a function under jit, vmap or grad)."""
    return isinstance(v, jax.core.Tracer)


def show(v) -> str:
    """A short description of a value for a message: its type and (at most 60 chars of) repr."""
    if isinstance(v, (np.ndarray, jax.Array)) and not traced(v):
        a = np.asarray(v)
        if a.size > 6:
            body = f"shape {a.shape} {a.dtype}"
            if a.dtype.kind in "iuf":
                bad = a[~np.isfinite(a)] if a.dtype.kind == "f" else a[:0]
                body += f", e.g. {bad.reshape(-1)[0]}" if bad.size else ""
            return f"array of {body}"
        return f"{type(v).__name__} {np.array2string(a, threshold=6)} ({a.dtype})"
    text = repr(v)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{type(v).__name__} {text}"


def _refuse(name: str, v, allowed: str, error: type[InputError] = InputError):
    raise error(f"{name} must be {allowed}, got {show(v)}")


def _real_kind(v) -> str | None:
    """'i' or 'f' for a real number or real array (any nesting of lists), else None."""
    if isinstance(v, (bool, np.bool_, str, bytes)) or v is None:
        return None
    if isinstance(v, _SCALAR_TYPES):
        return "i" if isinstance(v, (int, np.integer)) else "f"
    dt = getattr(v, "dtype", None)
    if dt is not None and hasattr(v, "shape"):
        kind = getattr(dt, "kind", None) or np.dtype(dt).kind
        return {"i": "i", "u": "i", "f": "f"}.get(kind)
    return None


def _range_text(lo, hi, open_lo, open_hi) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"
    if lo is not None:
        return f"{'>' if open_lo else '≥'} {lo:g}"
    if hi is not None:
        return f"{'<' if open_hi else '≤'} {hi:g}"
    return ""


def number(
    name: str,
    v,
    *,
    positive: bool = False,
    nonneg: bool = False,
    lo: float | None = None,
    hi: float | None = None,
    open_lo: bool = False,
    open_hi: bool = False,
    finite: bool = True,
    none: bool = False,
    what: str = "",
    error: type[InputError] = InputError,
):
    """A real scalar ``v`` (Python, numpy or JAX number, or a 0-d array) as a Python float.

    Args:
      name: the argument's name for the message.
      positive / nonneg: v > 0 / v ≥ 0; lo, hi: bounds (closed unless open_lo / open_hi).
      finite: refuse NaN and ±inf (an infinite bound is allowed with finite=False).
      none: None is allowed and returned as is.
      what: words for the message's "what is allowed" (default: built from the bounds).
      error: the InputError subclass to raise (e.g. ``ReferenceStepError``).
    Returns:
      ``float(v)``; v itself when it is traced (only its shape is checked) or None.
    Raises:
      InputError naming ``name``, the value and what is allowed.
    """
    if none and v is None:
        return None

    def refuse(extra=""):  # the message is built only when needed (this runs on every call)
        fin = "finite " if finite else ""
        rng = _range_text(lo, hi, open_lo, open_hi)
        sign = "positive " if positive else "non-negative " if nonneg else ""
        base = f"a {sign}{fin}{'number' if sign else 'real number'}" + (f" {rng}" if rng else "")
        allowed = what or base
        _refuse(name, v, allowed + (" or None" if none else "") + extra, error)

    if traced(v):
        if jnp.ndim(v) != 0:
            refuse(" (a scalar)")
        return v
    if _real_kind(v) is None or np.ndim(v) != 0:
        refuse()
    try:
        f = float(v)
    except OverflowError:
        refuse()
    if math.isnan(f) or (finite and not math.isfinite(f)):
        refuse()
    ok = (
        (not positive or f > 0)
        and (not nonneg or f >= 0)
        and (lo is None or (f > lo if open_lo else f >= lo))
        and (hi is None or (f < hi if open_hi else f <= hi))
    )
    if not ok:
        refuse()
    return f


def count(
    name: str,
    v,
    *,
    lo: int = 1,
    hi: int | None = None,
    none: bool = False,
    error: type[InputError] = InputError,
):
    """An integer ``v`` ≥ lo (≤ hi): Python int, numpy integer or 0-d integer array, as an int.

    Floats are refused even when integral (a count is not a measurement); so are bools. Traced
    counts are refused too: a count fixes shapes, it must be static.
    """
    words = {0: "a non-negative integer", 1: "a positive integer"}
    allowed = words.get(lo, f"an integer ≥ {lo}") + (f" ≤ {hi}" if hi is not None else "")
    if none and v is None:
        return None
    if none:
        allowed += " or None"
    if traced(v) or _real_kind(v) != "i" or np.ndim(v) != 0:
        _refuse(name, v, allowed, error)
    i = int(v)
    if i < lo or (hi is not None and i > hi):
        _refuse(name, v, allowed, error)
    return i


def _shape_text(shape) -> str:
    letters = iter("BNMKL")
    dims = [str(d) if d is not None else next(letters) for d in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def array(
    name: str,
    v,
    shape: tuple | None = None,
    *,
    finite: bool = True,
    what: str = "",
    error: type[InputError] = InputError,
):
    """A real array (a list, numpy or JAX array; ints and float32 become float64) of ``shape``.

    Args:
      shape: the required shape, None for a free dimension (which must be ≥ 1: no empty
        batches); None: any shape.
      finite: refuse NaN and ±inf entries.
      what: the words for the message (default: "a real array of shape ...").
      error: the InputError subclass to raise (e.g. ``PolytopeError``).
    Returns:
      A float64 array: a JAX array stays a JAX array, anything else becomes numpy; a traced
      value is returned as is after the shape check.
    """

    def refuse(reason: str = ""):  # the message is built only when needed (runs every call)
        shape_txt = "" if shape is None else f" of shape {_shape_text(shape)}"
        allowed = what or f"a {'finite ' if finite else ''}real array{shape_txt}"
        raise error(f"{name} must be {allowed}, got {show(v)}" + (f": {reason}" if reason else ""))

    def shape_ok(s):
        if shape is None:
            return True
        return len(s) == len(shape) and all(
            d == want if want is not None else d >= 1 for d, want in zip(s, shape)
        )

    if traced(v):
        if _real_kind(v) is None or not shape_ok(jnp.shape(v)):
            refuse()
        return v
    if isinstance(v, jax.Array):
        kind = v.dtype.kind
        if kind not in "iuf":
            refuse()
        if not shape_ok(v.shape):
            refuse(f"{name} has shape {v.shape}")
        a = v if kind == "f" and v.dtype.itemsize == 8 else v.astype(jnp.float64)
        # on the host (zero-copy on the CPU): no kernel launch for the check
        if finite and kind == "f" and not np.isfinite(np.asarray(a)).all():
            refuse(f"{name} contains non-finite values")
        return a
    if isinstance(v, (str, bytes, bool, np.bool_)) or v is None:
        refuse()
    if isinstance(v, np.ndarray):
        raw = v
    else:
        try:
            raw = np.asarray(v)
        except (TypeError, ValueError, OverflowError):  # ragged lists and the like
            refuse()
    kind = raw.dtype.kind
    if kind not in "iuf":
        refuse()
    if not shape_ok(raw.shape):
        refuse(f"{name} has shape {raw.shape}")
    a = raw if raw.dtype == np.float64 else raw.astype(np.float64)
    if finite and kind == "f" and not np.isfinite(a).all():
        refuse(f"{name} contains non-finite values")
    return a


def vector(name: str, v, n: int | None = None, **kw):
    """A real vector of length n (None: any length ≥ 1); see :func:`array`."""
    return array(name, v, (n,), **kw)


def batch(name: str, v, last: int = 4, **kw):
    """A non-empty batch of rows, shape (B, last); see :func:`array`."""
    return array(name, v, (None, last), **kw)


def matrix(name: str, v, n: int | None = None, *, symmetric_pd: bool = False, **kw):
    """A square real matrix (n, n) (n None: any size); symmetric_pd: also symmetric positive
    definite (to a relative 1e-8), e.g. an ellipsoid's P."""
    a = array(name, v, (n, n), **kw)
    if n is None and not traced(a) and a.shape[0] != a.shape[1]:
        _refuse(name, v, "a square real matrix")
    if symmetric_pd and not traced(a):
        m = np.asarray(a)
        scale = max(float(np.max(np.abs(m))), 1e-300)
        sym = np.max(np.abs(m - m.T)) <= 1e-8 * scale
        if not (sym and np.min(np.linalg.eigvalsh((m + m.T) / 2)) > 0):
            _refuse(name, v, "a symmetric positive definite matrix")
    return a


def instance(name: str, v, cls, what: str = ""):
    """``v`` itself when it is an instance of ``cls`` (a type or a tuple of types)."""
    if not isinstance(v, cls):
        names = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
        _refuse(name, v, what or f"a {names}")
    return v


def choice(name: str, v, options: Iterable):
    """``v`` when it is one of ``options`` (strings, compared exactly)."""
    opts = tuple(options)
    if not isinstance(v, str) or v not in opts:
        _refuse(name, v, "one of " + ", ".join(map(str, opts)))
    return v


def flag(name: str, v):
    """A bool (Python or numpy) as a Python bool; 0, 1, strings and None are refused."""
    if not isinstance(v, (bool, np.bool_)):
        _refuse(name, v, "True or False")
    return bool(v)


def gain(K) -> np.ndarray:
    """A gain K (4,), u = K e (a (1, 4) row gain is accepted), as a float64 numpy vector."""
    if np.shape(K) == (1, 4) and not isinstance(K, str):
        K = np.asarray(K)[0]  # a row gain
    return np.asarray(vector("K", K, 4, what="4 finite numbers (u = K e)"))


def mu_vertices(vertices, name="vertices") -> np.ndarray:
    """Vertices (μ1, μ2, μ3) of a polytope, (m, 3) with m ≥ 1 (one (3,) vertex is accepted)."""
    what = "a finite (m, 3) array of (μ1, μ2, μ3)"
    v = np.asarray(array(name, vertices, what=what))
    if v.ndim == 1:
        v = v[None]
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
        raise InputError(f"{name} must be {what}, got {show(vertices)}")
    return v


def error_map(J) -> np.ndarray:
    """The initial error map J (4, 2) of rank 2 (e(0) = J δ, ``satcert.initial_error_map``)."""
    what = "a finite rank-2 (4, 2) matrix"
    j = np.asarray(array("J", J, (4, 2), what=what))
    if np.linalg.matrix_rank(j) < 2:
        raise InputError(f"J must be {what}, got {show(J)}")
    return j


def pd_matrix(name: str, P) -> np.ndarray:
    """A symmetric positive definite 4×4 matrix (an ellipsoid's P), InputError otherwise."""
    return np.asarray(matrix(name, P, 4, symmetric_pd=True))


def decay_rate(rate) -> float:
    """A decay rate [1/s] ≥ 0 (finite)."""
    return number("the decay rate", rate, nonneg=True)


def region_radius(radius) -> float:
    """A certified region's radius > 0 (finite)."""
    return number("radius", radius, positive=True)
