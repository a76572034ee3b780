"""The torque limit ±u_max seen in the error coordinates e = ξ − ξ_ref (docs/saturation.md §2–3).

Along a step (the pseudo-passive reference step, or a gait's step passed as a :class:`Track`),
the torque τ = (w − β)/α saturates once |K e| exceeds ū = min_t |α_ref(t)| (u_max − |τ_ref(t)|)
(:func:`saturation_model`); initial velocity errors enter e(0) = J δ exactly linearly
(:func:`initial_error_map`); c(t) = ∂τ_pp/∂e is the first-order torque change the frozen model
leaves out (:func:`torque_sensitivity`). The certificates built on this model are in
:mod:`jaxacro.satcert` (one step) and :mod:`jaxacro.walking.certify` (the walker), which
re-export these names.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import coords
from . import validate as vd
from .errors import InputError
from .model import Params
from .reference import Reference, pseudo_passive_torque

__all__ = [
    "SaturationModel",
    "Track",
    "track",
    "saturation_model",
    "initial_error_map",
    "torque_sensitivity",
]


class SaturationModel(NamedTuple):
    """The torque limit ±u_max seen in the error coordinates (docs/saturation.md §2).

    Fields:
      u_max: the torque limit [Nm].
      w_limit: ū = min_t |α_ref(t)| (u_max − |τ_ref(t)|), the guaranteed unsaturated range of
        K e in w units (dξ4/dt) [rad/s⁴-like units of w].
      t_worst: the time [s] at which the minimum is attained.
      t, alpha_ref, tau_ref: the reference nodes (n,), α(x_ref(t)) and τ_ref(t) = −β/α there.
      model: "frozen" (α, β at x_ref: the dead-zone acts on K e) or "first_order" (it acts on
        (K + α_ref c(t)) e, c = ∂τ_pp/∂e; docs/saturation.md §2).
      offsets, limits: the inclusion rows, (n_k, 4) and (n_k,): E must lie in
        |(K + offsets_k − G) e| ≤ limits_k for every k (G = 0 for the linear region). Frozen:
        one row, offset 0, limit ū; first-order: α_ref c and |α_ref|(u_max − |τ_ref|) at every
        ``every``-th node.
    """

    u_max: float
    w_limit: float
    t_worst: float
    t: np.ndarray
    alpha_ref: np.ndarray
    tau_ref: np.ndarray
    model: str = "frozen"
    offsets: np.ndarray = np.zeros((1, 4))
    limits: np.ndarray | None = None


@jax.jit
def _alphas(p: Params, xs):
    return jax.vmap(lambda x: coords.alpha(p, x))(xs)


class Track(NamedTuple):
    """What the saturation model needs of a step: the model, the nodes t (n,), x (n, 4) and
    τ_ref (n,) over [0, T], and w_ref (n,) there, None for the pseudo-passive reference step
    (w_ref = 0; a gait's step: ``walking.certify.gait_track``, docs/saturation.md §10)."""

    params: Params
    t: np.ndarray
    x: np.ndarray
    tau: np.ndarray
    w: np.ndarray | None = None


def track(ref) -> Track:
    """The :class:`Track` of a reference step (a :class:`Track` is returned as it is)."""
    vd.instance("ref", ref, (Reference, Track), "a reference.Reference or a satcert.Track")
    if isinstance(ref, Track):
        return ref
    return Track(params=ref.params, t=ref.t, x=ref.x, tau=ref.tau)


def saturation_model(
    ref: Reference | Track, u_max: float, model: str = "frozen", every: int = 32
) -> SaturationModel:
    """ū = min over the reference nodes of |α_ref(t)| (u_max − |τ_ref(t)|); docs/saturation.md §2.

    Args:
      ref: the reference step (nodes every T/n; the minimum is taken over all of them), or a
        :class:`Track` (a gait's step: ``walking.certify.gait_track``; docs/saturation.md §10).
      u_max: torque limit [Nm]; must exceed max_t |τ_ref(t)| (else the reference itself
        saturates and no error is certifiable).
      model: "frozen" (the default, α and β at the reference) or "first_order" (the first-order
        change c(t) e of the pseudo-passive torque included, sampled at every ``every``-th node).
    Returns:
      :class:`SaturationModel`.
    Raises:
      InputError: u_max not a finite number above max |τ_ref|.
    """
    u = vd.number("u_max", u_max, positive=True, what="a positive finite torque limit [Nm]")
    vd.choice("model", model, ("frozen", "first_order"))
    every = vd.count("every", every)
    tr = track(ref)
    alpha = np.asarray(_alphas(tr.params, tr.x))
    tau = np.asarray(tr.tau)
    tmax = float(np.max(np.abs(tau)))
    if not (np.isfinite(u) and u > tmax):
        raise InputError(
            f"u_max must exceed the reference's peak torque max|τ_ref| = {tmax:.4g} Nm, got {u_max}"
        )
    wl = np.abs(alpha) * (u - np.abs(tau))
    i = int(np.argmin(wl))
    t = np.asarray(tr.t)
    if model == "frozen":
        offsets, limits = np.zeros((1, 4)), np.array([wl[i]])
    elif model == "first_order":
        k = slice(None, None, max(1, int(every)))
        offsets = alpha[k, None] * torque_sensitivity(ref, every)
        limits = wl[k]
    else:
        raise InputError(f"model must be 'frozen' or 'first_order', got {model!r}")
    return SaturationModel(
        u_max=u,
        w_limit=float(wl[i]),
        t_worst=float(t[i]),
        t=t,
        alpha_ref=alpha,
        tau_ref=tau,
        model=model,
        offsets=offsets,
        limits=limits,
    )


def initial_error_map(ref: Reference | Track) -> np.ndarray:
    """J (4, 2) with e(0) = ξ(x(0)) − ξ_ref(0) = J δ for x(0) = (q_ref(0), dq_ref(0)·(1 + δ)).

    ξ1, ξ3 depend on q only, and (ξ2, ξ4) = Φ2(q) dq (docs/saturation.md §3), so e(0) is exactly
    linear in δ: rows 2 and 4 of J are Φ2(q_ref(0)) diag(dq_ref(0)), rows 1 and 3 are zero.
    ``ref``: the reference step or a :class:`Track` (a gait's: x_ref(0) its post-impact state).
    """
    tr = track(ref)
    x0 = np.asarray(tr.x[0], dtype=np.float64)
    m = np.asarray(coords.phi2(tr.params, jnp.asarray(x0[:2])))
    J = np.zeros((4, 2))
    J[1] = m[0] * x0[2:]
    J[3] = m[1] * x0[2:]
    return J


def torque_sensitivity(ref: Reference | Track, every: int = 16) -> np.ndarray:
    """c(t) = ∂τ_pp/∂e at the reference, τ_pp(x) = −β(x)/α(x): the first-order change of the
    pseudo-passive torque with the error, which the saturation model neglects (α, β frozen at
    x_ref; docs/saturation.md §2). c = (∂ξ/∂x)⁻ᵀ ∇_x τ_pp at every ``every``-th reference node.
    On a :class:`Track` with w_ref (a gait's step), τ_pp(x) = (w_ref(t) − β(x))/α(x)
    (docs/saturation.md §10).

    Returns:
      c, shape (n, 4) [Nm per unit of e].
    """
    tr = track(ref)
    k = slice(None, None, max(1, int(every)))
    if tr.w is not None:
        return np.asarray(_sensitivities_w(tr.params, tr.x[k], tr.w[k]))
    return np.asarray(_sensitivities(tr.params, tr.x[k]))


def _xi_solve(p, x, grad):
    """(∂ξ/∂x)⁻ᵀ grad: a gradient in x as a gradient in e."""
    jx = jax.jacfwd(lambda y: coords.to_xi(p, y))(x)
    return jnp.linalg.solve(jx.T, grad)


@jax.jit
def _sensitivities_w(p, xs, ws):
    def one(x, w):
        return _xi_solve(p, x, jax.grad(lambda y: coords.torque_for(p, y, w))(x))

    return jax.vmap(one)(xs, ws)


@jax.jit
def _sensitivities(p: Params, xs):
    def one(x):
        return _xi_solve(p, x, jax.grad(lambda y: pseudo_passive_torque(p, y))(x))

    return jax.vmap(one)(xs)
