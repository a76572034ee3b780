"""Vectorisable float64 sin/cos and arctan for the batched rollout kernel on XLA:CPU, and the
per-backend choices of how the kernels are compiled.

Why this exists (measured with ``experiments.benchmark``, see its breakdown):

* XLA:CPU's float64 ``sin``, ``cos`` and ``atan2`` are far slower inside a fused loop than a
  polynomial: they made up ~80% of a batched closed-loop rollout.
* A polynomial written with plain ``jnp`` arithmetic consists of *cheap* ops, which XLA's fusion
  pass duplicates into every consumer fusion (about ten per RK4 stage), recomputing it each time.
  Ending each result with a division by an exact runtime 1 (``x / (1 + 0·x)``) makes its last op
  *expensive*, so XLA materialises it once instead (``lax.optimization_barrier`` does not help:
  the CPU pipeline removes barriers before fusion; a ``lax.cond`` with trivial branches becomes
  a select). This halves the cost of a stage (docs/performance.md §2).

Per backend: the polynomials are used where JAX's default backend is the CPU; on a GPU or TPU
the backend's own sin, cos and arctan (``use_polynomials``, chosen at trace time; the
environment variable JAXACRO_FASTMATH=poly|native forces one).

Accuracy (``tests/lib/test_fastmath.py``): under ``jit``, sincos within 4e-16 of ``numpy`` for
|x| ≤ 1e3 and arctan within 2 ulp; a non-finite argument gives NaN (1 + 0·x is NaN there).
The two-part π of the reduction has a full-precision high part, so k·π_hi is exact only for
small k: un-jitted (no fused multiply-add) the error grows to about 6e-14 at |x| = 1e3. The
rollout's angles stay within a few π, where the reduction is exact either way.

Methods:
  sincos: k = round(x/π), r = x − kπ (Cody–Waite, two-part π) ∈ [−π/2, π/2]; sin x = (−1)^k
    sin r, cos x = (−1)^k cos r with Taylor polynomials to r²¹ and r²² (truncation < 1.2e-18).
  arctan: Cephes' atan: reduction |z| ≤ 0.66 → t = |z|; ≤ tan(3π/8) → (|z| − 1)/(|z| + 1) and
    + π/4; else −1/|z| and + π/2 (one division for all three), then the rational
    t + t³ P(t²)/Q(t²) (degrees 4 and 5; its division keeps the result in memory, so no
    division by 1 is needed), the low part of π/4 or π/2 added, sign restored.
  quotient: a / b with the one-division derivative (da − (a/b) db) / b (the kernel's divisions).
  compiler_options, kernel_jit: the compile options of the batched kernels (512-bit vectors on
    the CPU; docs/performance.md §3).
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp

from .errors import InputError

__all__ = [
    "sincos",
    "arctan",
    "materialise",
    "quotient",
    "use_polynomials",
    "compiler_options",
    "kernel_jit",
    "ENV_CHOICE",
    "ENV_VECTOR_WIDTH",
]

_PI_HI = 3.141592653589793
_PI_LO = 1.2246467991473532e-16  # π − _PI_HI
_SIN_C = tuple((-1.0) ** j / math.factorial(2 * j + 1) for j in range(1, 11))  # r³ … r²¹
_COS_C = tuple((-1.0) ** j / math.factorial(2 * j) for j in range(1, 12))  # r² … r²²
# Cephes atan: arctan t = t + t³ P(t²)/Q(t²) for |t| ≤ 0.66 (peak relative error ~1e-16)
_ATAN_P = (
    -6.485021904942025371773e1,
    -1.228866684490136173410e2,
    -7.500855792314704667340e1,
    -1.615753718733365076637e1,
    -8.750608600031904122785e-1,
)
_ATAN_Q = (
    1.945506571482613964425e2,
    4.853903996359136964868e2,
    4.328810604912902668951e2,
    1.650270098316988542046e2,
    2.485846490142306297962e1,
    1.0,
)
_ATAN_MID = 0.66
_PIO2_LO = 6.123233995736765886130e-17  # π/2 − fl(π/2)
_TAN_3PI_8 = 2.414213562373095
_PIO4 = math.pi / 4


# Chosen per backend, at trace time: the polynomials on XLA:CPU (where they are faster, see
# above); elsewhere (GPU, TPU) the backend's own sin, cos and arctan, and ``materialise`` is the
# identity. JAXACRO_FASTMATH=poly or native forces one choice (tests, measurements); a function
# already compiled keeps the choice it was traced with.
ENV_CHOICE = "JAXACRO_FASTMATH"


def use_polynomials() -> bool:
    """Whether the polynomials are used: JAXACRO_FASTMATH (auto | poly | native; default auto,
    i.e. the polynomials exactly when JAX's default backend is the CPU)."""
    choice = os.environ.get(ENV_CHOICE, "auto")
    if choice not in ("auto", "poly", "native"):
        raise InputError(f"{ENV_CHOICE} must be auto, poly or native, got {choice!r}")
    return jax.default_backend() == "cpu" if choice == "auto" else choice == "poly"


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = c + z * acc
    return acc


def _materialised_one(x):
    """An exact 1 that XLA cannot fold: dividing by it makes a result 'expensive' (see above)."""
    return 1.0 + 0.0 * x


@jax.custom_jvp
def quotient(a, b):
    """a / b, with the derivative written around one division:

        d(a/b) = (da − (a/b) db) / b

    (JAX's own rule, da/b − a db/b², divides twice; transposed for reverse mode this one shares
    the cotangent's division ct/b between a and b)."""
    return a / b


@quotient.defjvp
def _quotient_jvp(primals, tangents):
    (a, b), (da, db) = primals, tangents
    q = a / b
    return q, (da - q * db) / b


@jax.custom_jvp
def materialise(x):
    """x itself (exactly, for finite x), computed once: XLA keeps the result of the division by
    an exact runtime 1 in memory instead of re-deriving x inside every consumer fusion (see
    the module docstring). Used on the field's outputs of each Runge–Kutta stage, which the
    later stages combine many times. Non-finite x gives NaN."""
    return x / _materialised_one(x) if use_polynomials() else x


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    # the identity's derivative (the division by an exact 1 is not differentiated), kept in
    # memory as well: the tangent (and, transposed, the cotangent) of a kept value has as many
    # consumers as the value (4.2× faster reverse-mode gradients of the DOP853 rollout)
    (x,), (dx,) = primals, tangents
    return materialise(x), (dx / _materialised_one(x) if use_polynomials() else dx)


def _sincos(x):
    if not use_polynomials():
        return jnp.sin(x), jnp.cos(x)
    k = jnp.floor(x * (1 / math.pi) + 0.5)
    r = (x - k * _PI_HI) - k * _PI_LO  # r ∈ [−π/2, π/2], x = r + kπ
    r2 = r * r
    sign = 1.0 - 2.0 * ((k - 2 * jnp.floor(0.5 * k)) != 0)  # (−1)^k
    one = _materialised_one(x)
    # each output needs only its own polynomial (no quadrant swap), so neither is computed twice
    s = sign * (r + r * r2 * _horner(r2, _SIN_C)) / one
    c = sign * (1.0 + r2 * _horner(r2, _COS_C)) / one
    return s, c


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) elementwise, float64 (see the module docstring).

    The derivative rule is the exact d sin = cos dx, d cos = −sin dx.

    Args:
      x: array of any shape (float64).
    Returns:
      (sin x, cos x), each of the shape of x.
    """
    return _sincos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def _arctan(z):
    if not use_polynomials():
        return jnp.arctan2(z, _materialised_one(z))  # not XLA:CPU's atan kernel (coords._arctan)
    a = jnp.abs(z)
    mid = a > _ATAN_MID
    big = a > _TAN_3PI_8
    num = jnp.where(big, -1.0, jnp.where(mid, a - 1.0, a))
    den = jnp.where(big, a, jnp.where(mid, a + 1.0, 1.0))
    t = num / den
    off = jnp.where(big, 2 * _PIO4, jnp.where(mid, _PIO4, 0.0))
    lo = jnp.where(big, _PIO2_LO, jnp.where(mid, 0.5 * _PIO2_LO, 0.0))
    t2 = t * t
    r = off + (t + (t * t2 * _horner(t2, _ATAN_P) / _horner(t2, _ATAN_Q) + lo))
    return jnp.where(z < 0, -r, r)


@jax.custom_jvp
def arctan(z):
    """arctan z elementwise, float64 (see the module docstring); d arctan = dz / (1 + z²).

    Args:
      z: array of any shape (float64).
    Returns:
      arctan z in (−π/2, π/2), the shape of z.
    """
    return _arctan(z)


@arctan.defjvp
def _arctan_jvp(primals, tangents):
    (z,), (dz,) = primals, tangents
    return arctan(z), dz / (1.0 + z * z)


# --------------------------------------------------------------------------------------------
# Compile options of the batched kernels


ENV_VECTOR_WIDTH = "JAXACRO_VECTOR_WIDTH"


def compiler_options() -> dict:
    """XLA compile options of the batched kernels (``kernel_jit``), chosen per backend.

    On XLA:CPU the kernels prefer 512-bit vectors (``xla_cpu_prefer_vector_width``; XLA's
    default is 256): LLVM uses them where the CPU has AVX-512 and falls back to the widest it
    has elsewhere. The batched rollout is about 1.25× faster so, with the same results
    (``tests/lib/test_vector_width.py``; the kernels avoid XLA's vectorised atan, whose 512-bit
    build is wrong, see ``coords._arctan``). None elsewhere. JAXACRO_VECTOR_WIDTH=256 or 512
    forces a width on the CPU (auto: 512).
    """
    choice = os.environ.get(ENV_VECTOR_WIDTH, "auto")
    if choice not in ("auto", "256", "512"):
        raise InputError(f"{ENV_VECTOR_WIDTH} must be auto, 256 or 512, got {choice!r}")
    if jax.default_backend() != "cpu":
        return {}
    return {"xla_cpu_prefer_vector_width": 256 if choice == "256" else 512}


def _top_level() -> bool:
    """Whether no JAX trace is active (JAX's own test; False, i.e. no options, if it is gone)."""
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # pragma: no cover - a JAX without it
        return False
    return trace_state_clean()


def kernel_jit(fun=None, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with ``compiler_options()``, which are read at
    each call (the backend is known by then; one compiled function per choice). Usable as a
    decorator, also through ``functools.partial(kernel_jit, static_argnames=...)``. Under an
    outer trace (``jax.jit``, ``jax.grad``, ``jax.vmap``) the call is inlined into the outer
    computation, compiled with the outer options (JAX allows compile options only at the top
    level).

    The wrapper's ``jitted()`` returns the ``jax.jit`` object of the current choice (for
    ``lower``, ``_cache_size``)."""
    if fun is None:
        return functools.partial(kernel_jit, **jit_kwargs)
    by_choice = {}

    plain = jax.jit(fun, **jit_kwargs)

    def jitted():
        options = compiler_options()
        if not options:
            return plain
        key = tuple(sorted(options.items()))
        if key not in by_choice:
            by_choice[key] = jax.jit(fun, compiler_options=options, **jit_kwargs)
        return by_choice[key]

    @functools.wraps(fun)
    def call(*args, **kwargs):
        # compile options are only allowed on a top-level jit: inside a trace (jit, grad, vmap)
        # the call is inlined into the outer computation anyway
        return (jitted() if _top_level() else plain)(*args, **kwargs)

    call.jitted = jitted
    return call
