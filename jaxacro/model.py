"""The Acrobot as a two-link walker: physical parameters, θ, D, C, G, dynamics and energy.

State x = (q1, q2, dq1, dq2): q1 is the stance-leg angle from the upward vertical at the stance
foot (the unactuated pivot), q2 the relative swing-leg angle at the hip (actuated by τ2).
Paper (1)–(7); docs/method.md §1.

All dynamics in jaxacro share one signature, ``dynamics(params, x, tau) -> dx``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError

__all__ = [
    "Params",
    "Theta",
    "DEFAULT_PARAMS",
    "theta",
    "mass_matrix",
    "coriolis",
    "gravity",
    "dynamics",
    "energy",
    "numbers_from_dict",
    "register_parameters",
]

_FIELDS = ("m1", "m2", "l1", "l2", "I1", "I2", "g")


# Each parameter must lie in this range (SI units): outside it θ1..θ5 and the dynamics underflow or
# overflow in float64 (a length of 1e-300 gives θ3 = 0; 1e300 gives θ1 = inf).
PARAM_RANGE = (1e-9, 1e9)


def _is_concrete_number(v) -> bool:
    """Whether v is a concrete real number or real array (Python, numpy or a concrete jax array).

    Tracers (under jit/vmap/grad) are not concrete; booleans, None, strings and other objects
    are not numbers.
    """
    if isinstance(v, jax.core.Tracer):
        return False
    if isinstance(v, (bool, np.bool_)):
        return False
    if isinstance(v, (int, float, np.floating, np.integer)):
        return True
    if isinstance(v, (np.ndarray, jax.Array)):
        return v.dtype.kind in "iuf"
    return False


@dataclasses.dataclass(frozen=True)
class Params:
    """Physical parameters of the Acrobot (SI units).

    m1 sits at the hip, a distance l1 from the stance foot; m2 a distance l2 from the hip.
    I1, I2 are the link inertias about their centres of mass. A pytree (so it can be vmapped
    for model-mismatch studies). Constructing one validates it (:func:`_validate`): every leaf
    a real number or array (not a bool, None or string), finite, in ``PARAM_RANGE``, array
    leaves of one shape, and for a scalar set Lemma 2.1's θ1 > θ3, θ2 > θ3; traced leaves (a
    ``Params`` built inside jit/vmap) are checked when concrete. Pytree operations (jit, vmap,
    grad, ``jax.tree.map``) rebuild a ``Params`` from its leaves without validation: their
    leaves are tracers, gradients or placeholders, not parameter sets.
    """

    m1: float
    m2: float
    l1: float
    l2: float
    I1: float
    I2: float
    g: float = 9.81

    def __post_init__(self):
        _validate(self)

    @classmethod
    def from_dict(cls, d: dict) -> Params:
        """Parameters from a mapping m1, m2, l1, l2, I1, I2 (and optional g) of real numbers.

        Strict: booleans, None, strings, lists and unknown or missing keys raise InputError.
        """
        return cls(**numbers_from_dict(d, _FIELDS))

    @classmethod
    def from_json(cls, path: str | Path) -> Params:
        """Loads parameters from a JSON object with keys m1, m2, l1, l2, I1, I2 (and optional g)."""
        try:
            d = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise InputError(f"parameter file not found: {path}") from None
        except json.JSONDecodeError as err:
            raise InputError(f"parameter file {path} is not valid JSON: {err}") from None
        if not isinstance(d, dict):
            raise InputError(f"parameter file {path} must hold a JSON object")
        return cls.from_dict(d)

    def to_dict(self) -> dict:
        return {f: float(getattr(self, f)) for f in _FIELDS}

    def replace(self, **changes) -> Params:
        return dataclasses.replace(self, **changes)


def register_parameters(cls, fields: tuple[str, ...]) -> None:
    """Register the frozen dataclass ``cls`` of physical parameters as a pytree whose leaves are
    ``fields`` (keyed by name). Pytree operations rebuild it without ``__post_init__``: their
    leaves are tracers, gradients or placeholders, not parameter sets to validate."""

    def unflatten(_aux, leaves):
        obj = object.__new__(cls)
        for f, v in zip(fields, leaves, strict=True):
            object.__setattr__(obj, f, v)
        return obj

    jax.tree_util.register_pytree_with_keys(
        cls,
        lambda o: (tuple((jax.tree_util.GetAttrKey(f), getattr(o, f)) for f in fields), None),
        unflatten,
        flatten_func=lambda o: (tuple(getattr(o, f) for f in fields), None),
    )


register_parameters(Params, _FIELDS)


def numbers_from_dict(d, fields: tuple[str, ...], what: str = "parameter") -> dict[str, float]:
    """The real numbers of a mapping whose keys are ``fields`` (the last, g, optional).

    Strict: a non-dict, unknown or missing keys, booleans, None, strings, lists and integers too
    large for a float raise InputError, naming the key (``what`` words the message: "parameter",
    "walker parameter").
    """
    if not isinstance(d, dict):
        raise InputError(f"{what}s must be a JSON object / dict, got {type(d).__name__}")
    unknown = set(d) - set(fields)
    if unknown:
        raise InputError(f"unknown {what}(s) {sorted(map(str, unknown))}; expected {list(fields)}")
    missing = [f for f in fields[:-1] if f not in d]
    if missing:
        raise InputError(f"missing {what}(s) {missing}")
    vals = {}
    for k, v in d.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"{what} {k} must be a number, got {_describe(v)}")
        try:
            vals[k] = float(v)
        except OverflowError:
            raise InputError(f"{what} {k} is too large: {_describe(v)}") from None
    return vals


def _describe(v) -> str:
    text = repr(v)
    text = text if len(text) <= 40 else text[:37] + "..."
    return f"{type(v).__name__} {text}"


def _validate(p: Params) -> None:
    """Types, finiteness, range and shapes of every concrete leaf; Lemma 2.1 for a scalar set.

    Raises InputError naming the parameter. Traced leaves are skipped (checked when concrete).
    """
    lo, hi = PARAM_RANGE
    shapes = {}
    for f in _FIELDS:
        v = getattr(p, f)
        if isinstance(v, jax.core.Tracer):
            continue
        if not _is_concrete_number(v):
            raise InputError(f"parameter {f} must be a real number, got {_describe(v)}")
        try:
            a = np.asarray(v, dtype=np.float64)
        except OverflowError:
            raise InputError(f"parameter {f} is too large: {_describe(v)}") from None
        if not np.all(np.isfinite(a)):
            raise InputError(f"parameter {f} must be finite, got {_show(a)}")
        if not np.all(a > 0):
            raise InputError(f"parameter {f} must be positive, got {_show(a[a <= 0])}")
        if not np.all((a >= lo) & (a <= hi)):
            bad = a[(a < lo) | (a > hi)]
            raise InputError(
                f"parameter {f} = {_show(bad)} is outside [{lo:g}, {hi:g}] (SI units): "
                "the dynamics would underflow or overflow"
            )
        if a.ndim:
            shapes[f] = a.shape
        if a.ndim == 0:
            object.__setattr__(p, f, float(a))  # numpy / JAX scalars, float32: a Python float
        elif getattr(v, "dtype", None) != np.float64:
            object.__setattr__(p, f, a)  # float32 / integer arrays: float64
    if len(set(shapes.values())) > 1:
        raise InputError(f"array parameters must share one shape, got {shapes}")
    if shapes or any(isinstance(getattr(p, f), jax.core.Tracer) for f in _FIELDS):
        return  # a batch of plants (montecarlo.perturbed_params checks those) or traced leaves
    th = theta(p)
    # Lemma 2.1 assumes θ1 > θ3 and θ2 > θ3 (then d11 > 0 and D ≻ 0 for every q2).
    if not th.theta1 > th.theta3:
        raise InputError(
            f"parameters violate θ1 > θ3 (Lemma 2.1): θ1 = {th.theta1:.6g} ≤ θ3 = {th.theta3:.6g}"
        )
    if not th.theta2 > th.theta3:
        raise InputError(
            f"parameters violate θ2 > θ3 (Lemma 2.1): θ2 = {th.theta2:.6g} ≤ θ3 = {th.theta3:.6g}"
        )


def _show(a: np.ndarray) -> str:
    a = np.asarray(a).reshape(-1)
    return f"{a[0]:g}" if a.size == 1 else f"{a.size} values, e.g. {a[0]:g}"


class Theta(NamedTuple):
    """The five lumped parameters of paper (2), plus g."""

    theta1: float
    theta2: float
    theta3: float
    theta4: float
    theta5: float
    g: float


def theta(p) -> Theta:
    """The lumped parameters of a model: θ1 = (m1+m2) l1² + I1, θ2 = m2 l2² + I2, θ3 = m2 l1 l2,
    θ4 = (m1+m2) l1, θ5 = m2 l2 for ``Params``.

    Every function of the model layer takes its parameters through this one call, so it accepts
    ``Params``, a ``Theta`` itself (returned as is), or any parameter type with a ``to_theta()``
    method (e.g. ``jaxacro.walker.Walker``, the two-leg walker with identical legs).
    """
    if isinstance(p, Theta):
        return p
    if not isinstance(p, Params) and hasattr(p, "to_theta"):
        return p.to_theta()
    if not isinstance(p, Params):
        raise InputError(
            "the model must be a model.Params, a walker.Walker or a model.Theta, got "
            f"{_describe(p)}"
        )
    return Theta(
        theta1=(p.m1 + p.m2) * p.l1**2 + p.I1,
        theta2=p.m2 * p.l2**2 + p.I2,
        theta3=p.m2 * p.l1 * p.l2,
        theta4=(p.m1 + p.m2) * p.l1,
        theta5=p.m2 * p.l2,
        g=p.g,
    )


# Reference configuration of docs/method.md §10 (identified from the paper's H2 gains).
DEFAULT_PARAMS = Params(
    m1=4.777967, m2=1.759031, l1=0.250999, l2=0.250999, I1=0.340403, I2=0.009981, g=9.81
)


def _state(name: str, x, n: int = 4) -> None:
    """InputError unless x has n leading entries (shape only: x may be traced; no copy)."""
    shape = jnp.shape(x) if not isinstance(x, (str, bytes)) and x is not None else None
    if not shape or shape[0] != n:
        raise InputError(f"{name} must be an array of shape ({n},), got {_describe(x)}")


def mass_matrix(p: Params, q: jax.Array) -> jax.Array:
    """D(q) of paper (4), shape (2, 2)."""
    th = theta(p)
    c2 = jnp.cos(q[1])
    d11 = th.theta1 + th.theta2 + 2 * th.theta3 * c2
    d12 = th.theta2 + th.theta3 * c2
    return jnp.array([[d11, d12], [d12, th.theta2 + 0 * c2]])


def coriolis(p: Params, q: jax.Array, dq: jax.Array) -> jax.Array:
    """C(q, dq) of paper (5), shape (2, 2)."""
    th = theta(p)
    s2 = th.theta3 * jnp.sin(q[1])
    return jnp.array([[-s2 * dq[1], -s2 * (dq[0] + dq[1])], [s2 * dq[0], 0 * s2]])


def gravity(p: Params, q: jax.Array) -> jax.Array:
    """G(q) of paper (6): the gradient of the potential energy, shape (2,)."""
    th = theta(p)
    s12 = jnp.sin(q[0] + q[1])
    return jnp.array(
        [-th.theta4 * th.g * jnp.sin(q[0]) - th.theta5 * th.g * s12, -th.theta5 * th.g * s12]
    )


def dynamics(p: Params, x: jax.Array, tau: jax.Array) -> jax.Array:
    """dx/dt for D ddq + C dq + G = (0, τ2), paper (1); closed-form 2×2 solve.

    Args:
      p: parameters.
      x: state (q1, q2, dq1, dq2), shape (4,).
      tau: hip torque τ2 (scalar).
    Returns:
      dx/dt, shape (4,).
    """
    th = theta(p)
    _state("x", x)
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    d11 = th.theta1 + th.theta2 + 2 * th.theta3 * c2
    d12 = th.theta2 + th.theta3 * c2
    d22 = th.theta2
    h = th.theta3 * s2
    s12 = jnp.sin(q1 + q2)
    # right-hand side (0, τ) − C dq − G
    r1 = h * (2 * dq1 * dq2 + dq2**2) + th.g * (th.theta4 * jnp.sin(q1) + th.theta5 * s12)
    r2 = tau - h * dq1**2 + th.g * th.theta5 * s12
    det = d11 * d22 - d12**2
    ddq1 = (d22 * r1 - d12 * r2) / det
    ddq2 = (d11 * r2 - d12 * r1) / det
    return jnp.stack([dq1, dq2, ddq1, ddq2])


def energy(p: Params, x: jax.Array) -> jax.Array:
    """Total energy ½ dqᵀ D dq + g(θ4 cos q1 + θ5 cos(q1+q2)); conserved when τ2 = 0."""
    th = theta(p)
    _state("x", x)
    dq = x[2:]
    kinetic = 0.5 * dq @ mass_matrix(p, x[:2]) @ dq
    potential = th.g * (th.theta4 * jnp.cos(x[0]) + th.theta5 * jnp.cos(x[0] + x[1]))
    return kinetic + potential
