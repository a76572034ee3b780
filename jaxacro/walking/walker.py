"""A two-leg walker with identical legs: physical parameters, θ, body positions and energies.

Stance foot at the origin, x forward, y up; q1 is the stance-leg angle from the upward vertical,
q2 the relative angle of the swing leg at the hip (docs/walking.md §1):

    hip        = l (sin q1, cos q1)
    stance COM = a (sin q1, cos q1),                 a = l − b (from the foot)
    swing COM  = hip + b (sin(q1+q2), cos(q1+q2))
    swing foot = hip + l (sin(q1+q2), cos(q1+q2))

Each leg has mass m, inertia I_c about its centre of mass, and its centre of mass a distance b
from the hip; m_H is a point mass at the hip. The equations of motion have the form of the
Acrobot's (``jaxacro.model``) with

    θ1 = I_c + m a² + (m_H + m) l²,  θ2 = I_c + m b²,  θ3 = m l b,
    θ4 = m a + (m_H + m) l,          θ5 = m b.

Because both legs are identical, relabelling the legs after an impact gives the same model again.
A ``Walker`` is accepted wherever the model layer takes parameters (``model.theta`` calls
``Walker.to_theta``), so ``model.dynamics``, ``model.energy``, ``coords`` and ``errordyn`` work
unchanged.
Unlike ``Params`` it does not require θ2 > θ3 (that is I_c > m a b, false for a uniform rod with
b = l/2); s(q) ≠ 0 is then a property to check along the gait, not a consequence of the
parameters.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .. import validate
from ..errors import InputError
from ..model import PARAM_RANGE, Theta, numbers_from_dict, register_parameters

__all__ = [
    "Walker",
    "DEFAULT_WALKER",
    "positions",
    "swing_foot",
]

_FIELDS = ("m", "l", "b", "I_c", "m_H", "g")


@dataclasses.dataclass(frozen=True)
class Walker:
    """Physical parameters of the two-leg walker with identical legs (SI units; a pytree).

    Attributes:
      m: leg mass [kg]; l: leg length [m]; b: distance from the hip to each leg's centre of
        mass [m] (0 < b ≤ l); I_c: leg inertia about its centre of mass [kg m²] (≥ 0; 0 gives
        point-mass legs); m_H: hip point mass [kg] (≥ 0); g: gravity [m/s²].
    Validated on construction (:func:`_validate`; traced leaves are skipped). Pytree operations
    (jit, vmap, grad, ``jax.tree.map``) rebuild a ``Walker`` from its leaves without validation,
    like ``model.Params``.
    """

    m: float
    l: float  # noqa: E741
    b: float
    I_c: float
    m_H: float
    g: float = 9.81

    def __post_init__(self):
        _validate(self)

    @property
    def a(self):
        """Distance from the foot to the leg's centre of mass, a = l − b."""
        return self.l - self.b

    @property
    def total_mass(self):
        """m_H + 2 m."""
        return self.m_H + 2 * self.m

    def to_theta(self) -> Theta:
        """θ of docs/walking.md §1 (the model layer's lumped parameters)."""
        a = self.l - self.b
        return Theta(
            theta1=self.I_c + self.m * a**2 + (self.m_H + self.m) * self.l**2,
            theta2=self.I_c + self.m * self.b**2,
            theta3=self.m * self.l * self.b,
            theta4=self.m * a + (self.m_H + self.m) * self.l,
            theta5=self.m * self.b,
            g=self.g,
        )

    def to_dict(self) -> dict:
        return {f: float(getattr(self, f)) for f in _FIELDS}

    @classmethod
    def from_dict(cls, d: dict) -> Walker:
        """A walker from {m, l, b, I_c, m_H[, g]}; extra keys are an error."""
        return cls(**numbers_from_dict(d, _FIELDS, "walker parameter"))

    def replace(self, **changes) -> Walker:
        return dataclasses.replace(self, **changes)


register_parameters(Walker, _FIELDS)


def _validate(w: Walker) -> None:
    """Each field a real number (or array: a batch of plants) in ``model.PARAM_RANGE``, m, l, b,
    g > 0 (I_c, m_H may be 0), b ≤ l and θ1 θ2 > θ3² (D(q) ≻ 0) for a scalar walker.

    Traced leaves (a Walker built inside jit/vmap) are skipped; raises InputError naming the field.
    """
    lo, hi = PARAM_RANGE
    vals = {}
    for f in _FIELDS:
        v = getattr(w, f)
        if validate.traced(v):
            continue
        zero_ok = f in ("I_c", "m_H")
        what = (
            ("non-negative" if zero_ok else "positive")
            + f", a finite real number in [{lo:g}, {hi:g}] (SI units)"
            + (" or 0" if zero_ok else "")
            + (", or an array of them" if np.ndim(v) else "")
        )
        if isinstance(v, (list, tuple)):  # a batch of plants is an array, not a list
            raise InputError(f"walker parameter {f} must be {what}, got {validate.show(v)}")
        conv = validate.array(f"walker parameter {f}", v, what=what)
        a = np.asarray(conv)
        object.__setattr__(w, f, float(a) if a.ndim == 0 else conv)  # float32 → float64
        if not np.all(((a >= lo) & (a <= hi)) | ((a == 0) & zero_ok)):
            raise InputError(f"walker parameter {f} must be {what}, got {validate.show(v)}")
        vals[f] = a
    if len(vals) < len(_FIELDS):
        return  # traced leaves: checked when concrete
    shapes = {a.shape for a in vals.values() if a.ndim}
    if len(shapes) > 1:
        raise InputError(f"array walker parameters must share one shape, got {sorted(shapes)}")
    if np.any(vals["b"] > vals["l"]):
        raise InputError(f"walker parameter b = {w.b} must not exceed the leg length l = {w.l}")
    th = w.to_theta()
    det = np.asarray(th.theta1 * th.theta2 - th.theta3**2 * (1 + 1e-12))
    if not np.all(det > 0):
        raise InputError(
            "walker mass matrix is singular (θ1 θ2 ≤ θ3²): give the legs inertia, a hip mass or "
            "b < l"
        )


# The walker of docs/walking.md §5: the paper's scale (l ≈ 0.25 m), uniform-rod legs.
DEFAULT_WALKER = Walker(m=1.0, l=0.25, b=0.125, I_c=1.0 * 0.25**2 / 12, m_H=3.0, g=9.81)


def positions(w: Walker, q, foot=(0.0, 0.0)) -> dict:
    """Positions of the bodies for q = (q1, q2) with the stance foot at ``foot``.

    Returns:
      dict of shape-(2,) arrays: "hip", "stance_com", "swing_com", "swing_foot", "stance_foot".
    """
    validate.instance("w", w, Walker, "a walker.Walker")
    validate.array("q", q, what="an array of shape (2,) (or (4,): the state)")
    foot = jnp.asarray(foot, dtype=jnp.result_type(q, float))
    e1 = jnp.stack([jnp.sin(q[0]), jnp.cos(q[0])])
    e12 = jnp.stack([jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])])
    hip = foot + w.l * e1
    return {
        "stance_foot": foot,
        "stance_com": foot + (w.l - w.b) * e1,
        "hip": hip,
        "swing_com": hip + w.b * e12,
        "swing_foot": hip + w.l * e12,
    }


def swing_foot(w: Walker, q):
    """The swing-foot position relative to the stance foot, shape (2,)."""
    return positions(w, q)["swing_foot"]
