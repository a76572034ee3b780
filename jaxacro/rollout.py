"""Closed-loop tracking of a reference on the full Acrobot: a jit-compiled, differentiable,
vmappable fixed-step rollout; paper §4, docs/method.md (the rollout).

The controller measures x, computes the error of the linearising coordinates
e = T(x) − ξ_ref(t), the virtual input w = w_ref(t) + K e (w_ref = 0 on the pseudo-passive
reference step) and the hip torque

    τ2 = (w − β(x)) / α(x),   optionally saturated to ±u_max (the paper uses 10 Nm),

and the plant integrates D ddq + C dq + G = (0, τ2) (paper (1)). The controller may use other
parameters than the plant (``ctrl``: model mismatch); by default both are ``plant``.

One entry point, ``rollout`` (and ``rollout_batch``, the same function jit-compiled under
``jax.vmap``), with three kinds of arguments:

  * traced (a new value never recompiles): the plant and controller parameters, the reference,
    K, x0 and the saturation level u_max (None = unsaturated);
  * ``cfg``: a ``RolloutConfig`` (hashable, static): the number of steps, whether saturation
    switches are located, the singularity threshold; presets ``DEFAULT``, ``SIMULATION`` (the
    simulations written to JSON) and ``MONTE_CARLO`` (the robustness sweeps);
  * ``save``: what comes back, ``"trajectory"`` (a ``Trajectory``: the time series on the grid)
    or ``"summary"`` (a ``Summary``: final state and errors, peak torque, flags; O(1) memory).

The pieces, so that a hybrid (walking) rollout can reuse them and add only a guard and a reset:

  * ``closed_loop(θ_ctrl, K, θ_plant=None, u_max=None, s_min)``: the fused controller + plant
    field ``(x, Drive) -> FieldEval`` in the lumped parameters θ (paper (2)); sin/cos of q1, q2
    (and q1 + q2 by the addition formulas) once per stage, shared by T(x), α, β and the
    dynamics; the drift accelerations computed for β are reused for the plant when the plant is
    the controller's model;
  * a reference signal: any pytree with ``T``, ``drive(t) -> Drive(ξ_ref(t), w_ref(t))`` and
    ``state(t) -> x_ref(t)`` (the protocol ``reference.ReferenceSignal``: the pseudo-passive
    ``Reference`` is one, cubic Hermite ξ_ref and w_ref = 0, and so is the walker's gait; no
    wrapper), evaluated at every stage time once per call, outside any ``vmap``, never held
    over a step;
  * the integrator: ``jaxacro.integrators.rk4_fsal`` (classical RK4, the evaluation at the end
    of a step is the first of the next: 4 evaluations a step) and ``rk4_split``; with
    ``RolloutConfig(method="dop853")`` the 8th-order ``erk_step`` / ``erk_split`` (12 a step),
    which reaches RK4-at-192-steps accuracy (~1e-7) in 12 steps on smooth, unsaturated runs.

Step size, chosen by the accuracy test against scipy ``solve_ivp`` (DOP853, rtol 1e-10) on the
same closed loop with the Table 1 gains (box, ‖K‖ ≈ 1.07e5, the highest), paper's case: 2048
steps (h = T/2048 ≈ 0.15 ms) give final-state errors < 1e-9 unsaturated. With saturation the
vector field is only Lipschitz where the clip switches and plain RK4 drops to low order there
(errors ~1e-6, not monotone in h); ``locate_switches=True`` splits each step containing a switch
at the located switching instant: errors < 7e-7 at 2048 steps and < 2e-7 at 4096 (±10 and
±25 Nm, every design; ``tests/lib/test_rollout.py``). The simulations written to JSON use 4096 steps
with located switches (``SIMULATION``).

Failure flags (sticky, per trajectory): ``singular`` — a stage state had |s(q)| < ``s_min``
(s(q) = det Φ2 / d11, paper (24); the transform and α degenerate there); ``nonfinite`` — a new
state was not finite; ``fell`` — the stance leg went through the ground, |q1| ≥ π/2 (the hip at
height l1 cos q1). When a flag trips the state is frozen at the last good state and stays finite,
so batches never produce NaN. Inside the kernel α is kept away from 0 (|s| ≥ s_min), so
gradients stay finite too (they carry no meaning for failed trajectories: mask them).

Success (``tracks``, the one criterion of the package): no flag and the state error at the end
of the step is at most ρ times the initial one, ‖x(T) − x_ref(T)‖∞ ≤ ρ‖x(0) − x_ref(0)‖∞,
ρ = ``RHO`` = 1.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import grids
from . import validate as V
from .errors import InputError
from .fastmath import arctan, kernel_jit, materialise, quotient, sincos
from .grids import equidistribute, stage_times
from .integrators import TABLEAUX, erk_split, erk_step, linear_crossing, rk4_fsal, rk4_split
from .model import Params, Theta, theta
from .reference import Drive, Reference, ReferenceSignal, reference_state, reference_xi

__all__ = [
    "RolloutConfig",
    "DEFAULT",
    "SIMULATION",
    "MONTE_CARLO",
    "SAVE",
    "DEFAULT_CHUNK",
    "RHO",
    "tracks",
    "Flags",
    "Trajectory",
    "Summary",
    "Drive",
    "ReferenceSignal",
    "StepSignal",
    "FieldEval",
    "closed_loop",
    "rollout",
    "rollout_batch",
    "closed_loop_field",
    "control",
    "initial_state",
    "stage_times",
    "node_times",
    "equidistribute",
    "equidistributing_density",
    "Consts",
    "consts",
    "plant_accel",
    "check_model",
    "keep_stage_states",
    "saturation_mode",
    "min_abs_s",
]


# --------------------------------------------------------------------------------------------
# Settings, the success criterion, the outputs


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of a rollout (hashable: a jit static argument; a new value recompiles).

    n_steps: fixed steps over [0, T] (h = T / n_steps on the uniform grid).
    locate_switches: with saturation, redo each step in which the clip switches as two RK4
      steps split at the located switching instant (restores RK4's order; under ``vmap`` the
      conditional becomes a select, about 3× the cost); ignored without saturation.
    s_min: threshold on |s(q)| (paper (24)) of the ``singular`` flag; |s| along the default
      reference is about 4.5–4.6; below 0.1 the torque needed for a given w is ~50 times
      larger than on the reference and T⁻¹ is nearly singular.
    method: the fixed-step integrator, a key of ``integrators.TABLEAUX``: ``"rk4"`` (classical
      RK4, 4 field evaluations a step) or ``"dop853"`` (Dormand–Prince's 8th-order formula, 12
      a step; for smooth, unsaturated runs it reaches RK4's accuracy at 192 steps with 12 steps,
      5× fewer evaluations: see ``experiments.benchmark``); ``"dopri5"`` and ``"tsit5"``
      (5th order, 6 a step).
    grading: h_first / h_last ≥ 1 of a grid whose steps shrink geometrically towards t = T
      (``node_times``; 1: uniform). On the pseudo-passive step the closed loop gets fast at the
      end of the step (|τ2| grows from ~30 to ~170 Nm over the last 4% of T with the H2 gain)
      and nearly all of a uniform grid's error is made in its last few steps: a graded grid
      of the same cost is far more accurate there (``experiments.benchmark``).
    density: a step density g on M equal cells of s = t/T ∈ [0, 1] (M positive numbers), or
      None; the grid equidistributes it, ∫_{t_k}^{t_k+1} g = (1/N) ∫_0^T g (``node_times``):
      h(t) ∝ 1/g(t). ``equidistributing_density`` measures the g that makes every step's
      local error alike along given trajectories; excludes ``grading`` ≠ 1.
    """

    n_steps: int = 2048
    locate_switches: bool = False
    s_min: float = 0.1
    method: str = "rk4"
    grading: float = 1.0
    density: tuple | None = None

    def __post_init__(self):
        set_ = functools.partial(object.__setattr__, self)
        set_("n_steps", V.count("n_steps", self.n_steps))
        set_("locate_switches", V.flag("locate_switches", self.locate_switches))
        guard = "a positive finite number (it guards α ≠ 0)"
        set_("s_min", V.number("s_min", self.s_min, positive=True, what=guard))
        V.choice("method", self.method, TABLEAUX)
        uniform = "a finite number ≥ 1 (1: uniform)"
        set_("grading", V.number("grading", self.grading, lo=1.0, what=uniform))
        if self.density is not None:
            set_("density", grids.check_density(self.density))
            if self.grading != 1.0:
                raise InputError("give either grading or density, not both")

    def replace(self, **changes) -> RolloutConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


DEFAULT = RolloutConfig()
"""2048 steps, switches not located: training losses, benchmarks, unsaturated runs."""
SIMULATION = RolloutConfig(n_steps=4096, locate_switches=True)
"""The simulations written to JSON (final-state error < 2e-7 against ``solve_ivp``)."""
MONTE_CARLO = RolloutConfig(n_steps=2048, locate_switches=True)
"""The Monte-Carlo robustness sweeps (``jaxacro.montecarlo``)."""

SAVE = ("trajectory", "summary")
DEFAULT_CHUNK = 512  # trajectories per vmapped chunk of ``rollout_batch``

RHO = 1.0
"""ρ of the success criterion ``tracks``: the error may not grow over the step."""


def tracks(failed, x_err_final, x_err_initial, rho: float = RHO, tol: float = 0.0):
    """The success criterion: no failure flag and the state error does not grow by more than ρ,

        ‖x(T) − x_ref(T)‖∞ ≤ ρ ‖x(0) − x_ref(0)‖∞ + tol,     ρ = ``RHO`` = 1,

    (docs/method.md, the rollout; the paper gives none). tol is an absolute floor, 0 unless a
    caller states one (the Monte-Carlo sweeps use 1e-6, which matters only when x(0) = x_ref(0)).

    Args:
      failed: ``Flags.failed`` (bool, any shape); x_err_final, x_err_initial: ‖x(T) − x_ref(T)‖∞
        and ‖x(0) − x_ref(0)‖∞ (same shape).
    Returns:
      bool array of that shape (a JAX array; ``bool(...)`` for a scalar).
    """
    rho, tol = V.number("rho", rho, nonneg=True), V.number("tol", tol, nonneg=True)
    return jnp.logical_and(jnp.logical_not(failed), x_err_final <= rho * x_err_initial + tol)


class Flags(NamedTuple):
    """Sticky per-trajectory failure flags (bool arrays, batch-shaped under vmap).

    singular:  a state had |s(q)| < s_min (left the regular region of the transform, (24)).
    nonfinite: the integration produced a non-finite state.
    fell:      the stance leg went through the ground (|q1| ≥ π/2).
    """

    singular: jax.Array
    nonfinite: jax.Array
    fell: jax.Array

    @property
    def failed(self) -> jax.Array:
        """Any flag."""
        return self.singular | self.nonfinite | self.fell


class Trajectory(NamedTuple):
    """One closed-loop rollout on the grid (leading batch axis under ``rollout_batch``).

    t:     node times t_k (``node_times``; k T / n_steps on the uniform grid), shape (N+1,).
    x:     states (q1, q2, dq1, dq2) at the nodes, shape (N+1, 4); frozen after a flag trips.
    tau:   applied (saturated) hip torque τ2 at the nodes [Nm], shape (N+1,).
    e:     tracking error ξ(x_k) − ξ_ref(t_k) at the nodes, shape (N+1, 4).
    flags: ``Flags`` (scalars).
    """

    t: jax.Array
    x: jax.Array
    tau: jax.Array
    e: jax.Array
    flags: Flags


class Summary(NamedTuple):
    """What a Monte-Carlo sweep needs of one rollout, without the time series.

    x_final:  x(T), shape (4,).
    e0:       ξ(x(0)) − ξ_ref(0), shape (4,).
    e_final:  ξ(x(T)) − ξ_ref(T), shape (4,).
    x_err_final: ‖x(T) − x_ref(T)‖∞ (scalar).
    x_err_initial: ‖x(0) − x_ref(0)‖∞ (scalar).
    peak_tau: max_k |τ2(t_k)| over the nodes [Nm] (scalar).
    min_abs_s: min |s(q)| over all stage states (scalar; < s_min iff flagged singular).
    flags:    ``Flags``.
    """

    x_final: jax.Array
    e0: jax.Array
    e_final: jax.Array
    x_err_final: jax.Array
    x_err_initial: jax.Array
    peak_tau: jax.Array
    min_abs_s: jax.Array
    flags: Flags

    def tracks(self, rho: float = RHO, tol: float = 0.0) -> jax.Array:
        """``tracks`` of this rollout."""
        return tracks(self.flags.failed, self.x_err_final, self.x_err_initial, rho, tol)


# --------------------------------------------------------------------------------------------
# The reference as a signal of time


# ``Drive`` and the ``ReferenceSignal`` protocol are ``jaxacro.reference``'s (re-exported here):
# a ``Reference`` is itself a signal, and so is the walker's gait.


class StepSignal(NamedTuple):
    """A ``Reference`` wrapped as a ``ReferenceSignal`` (kept for a release: a ``Reference`` is
    itself one, ``Reference.drive``): ξ_ref by cubic Hermite interpolation
    (``reference.reference_xi``), w_ref = 0 (paper §4)."""

    ref: Reference

    @property
    def T(self) -> jax.Array:
        return self.ref.T

    def drive(self, t) -> Drive:
        return Drive(reference_xi(self.ref, t), jnp.zeros_like(t))

    def state(self, t) -> jax.Array:
        return reference_state(self.ref, t)


# --------------------------------------------------------------------------------------------
# The fused controller + dynamics kernel


class Consts(NamedTuple):
    """Loop-invariant constants of one parameter set θ (computed once per call, :func:`consts`):
    θ1, θ2, θ3, gθ4, gθ5 and c, k of p(q) (paper (12)); the kernel's and ``plant_accel``'s."""

    t1: jax.Array
    t2: jax.Array
    t3: jax.Array
    g4: jax.Array  # g θ4
    g5: jax.Array  # g θ5
    c: jax.Array  # c, k of p(q), paper (12)
    k: jax.Array


def consts(th: Theta) -> Consts:
    """The :class:`Consts` of the lumped parameters θ (paper (2))."""
    s = th.theta1 + th.theta2
    c = (th.theta2 - th.theta1) / jnp.sqrt(s**2 - 4 * th.theta3**2)
    k = jnp.sqrt((s - 2 * th.theta3) / (s + 2 * th.theta3))
    return Consts(
        t1=th.theta1, t2=th.theta2, t3=th.theta3, g4=th.g * th.theta4, g5=th.g * th.theta5, c=c, k=k
    )


# sin/cos and arctan: vectorisable float64 polynomials (jaxacro.fastmath). XLA:CPU's own float64
# sin/cos/atan2 made up ~80% of a batched rollout; the fastmath versions are polynomials whose
# results XLA materialises once per stage instead of recomputing them in every consumer fusion
# (about 2.3× faster batches than plain polynomials, 5× faster than jnp.sin/cos/arctan).


class FieldEval(NamedTuple):
    """One evaluation of the closed loop at a stage: dx/dt and e as 4-tuples, the applied τ2,
    the unsaturated τ2 and s(q) (scalars)."""

    dx: tuple
    tau: jax.Array
    tau_u: jax.Array
    e: tuple
    s: jax.Array


def _kernel(cc: Consts, cp: Consts | None, x, r: Drive, K, u_max, s_min) -> FieldEval:
    """Controller (constants cc) and plant (cp; None = same as controller) at one state.

    Same formulas as ``coords.to_xi``, ``coords.alpha_beta`` and ``model.dynamics``, with the
    trigonometry shared. Works component-wise (x is a 4-tuple of scalars, so that under ``vmap``
    everything is elementwise and fuses; no small matrix products). u_max None: unsaturated.
    """
    q1, q2, dq1, dq2 = x
    xi_ref = r.xi
    s1, c1 = sincos(q1)
    s2, c2 = sincos(q2)
    s12 = s1 * c2 + c1 * s2
    c12 = c1 * c2 - s1 * s2

    # --- controller: ξ = T(x), α, β (paper (12)–(19))
    d11 = cc.t1 + cc.t2 + 2 * cc.t3 * c2
    d12 = cc.t2 + cc.t3 * c2
    d22 = cc.t2
    det_d = d11 * d22 - d12 * d12  # det D > 0 for θ1, θ2 > θ3
    r1 = cc.g4 * c1 + cc.g5 * c12
    r2 = cc.g5 * c12
    # continuous branch of q2/2 + c arctan(k tan(q2/2)) (see coords._f)
    branch = 0.5 * q2 + arctan(quotient((cc.k - 1) * s2, (1 + cc.k) + (1 - cc.k) * c2))
    e = (
        q1 + 0.5 * q2 + cc.c * branch - xi_ref[0],
        d11 * dq1 + d12 * dq2 - xi_ref[1],
        cc.g4 * s1 + cc.g5 * s12 - xi_ref[2],
        r1 * dq1 + r2 * dq2 - xi_ref[3],
    )
    xi3 = e[2] + xi_ref[2]

    det_phi = d11 * r2 - d12 * r1  # det Φ2
    s = quotient(det_phi, d11)  # paper (24)
    # α = det Φ2 / det D, kept away from 0 (|s| ≥ s_min, d11 > 0) so that the kernel never
    # divides by 0; states with |s| < s_min are flagged singular by the caller.
    lim = s_min * d11
    det_phi_safe = jnp.where(jnp.abs(det_phi) >= lim, det_phi, jnp.where(det_phi >= 0, lim, -lim))
    h = cc.t3 * s2
    f1 = h * (2 * dq1 * dq2 + dq2 * dq2) + xi3
    f2 = -h * dq1 * dq1 + cc.g5 * s12
    n1 = d22 * f1 - d12 * f2  # det D · (drift accelerations D⁻¹(−C dq − G))
    n2 = d11 * f2 - d12 * f1
    w12 = dq1 + dq2
    beta0 = -cc.g4 * s1 * dq1 * dq1 - cc.g5 * s12 * w12 * w12  # β = beta0 + (r1 n1 + r2 n2)/det D

    w = r.w + (K[0] * e[0] + K[1] * e[1] + K[2] * e[2] + K[3] * e[3])  # w = w_ref + K e
    # τ2 = (w − β)/α with α = det Φ2 / det D: one division (each division's result is kept in
    # memory by XLA, the cheap products around it are recomputed where used)
    tau_u = quotient((w - beta0) * det_d - (r1 * n1 + r2 * n2), det_phi_safe)
    tau = tau_u if u_max is None else jnp.clip(tau_u, -u_max, u_max)

    # --- plant: D ddq + C dq + G = (0, τ2), paper (1)
    if cp is None:
        ddq1 = quotient(n1 - d12 * tau, det_d)
        ddq2 = quotient(n2 + d11 * tau, det_d)
    else:
        ddq1, ddq2 = plant_accel(cp, s1, s2, c2, s12, dq1, dq2, tau)
    return FieldEval(dx=(dq1, dq2, ddq1, ddq2), tau=tau, tau_u=tau_u, e=e, s=s)


def plant_accel(cp: Consts, s1, s2, c2, s12, dq1, dq2, tau):
    """ddq = D⁻¹ ((0, τ2) − C dq − G) in the plant's θ (paper (1)), component-wise.

    Args: cp: ``consts`` of the plant's θ; s1 = sin q1, s2, c2 = sin, cos q2,
    s12 = sin(q1 + q2); dq1, dq2; tau: the applied τ2 (scalars, or arrays under ``vmap``).
    Returns: (ddq1, ddq2). Shared by the fused kernel and the held-torque plant of
    ``jaxacro.sampled``."""
    pd11 = cp.t1 + cp.t2 + 2 * cp.t3 * c2
    pd12 = cp.t2 + cp.t3 * c2
    pd22 = cp.t2
    pdet = pd11 * pd22 - pd12 * pd12
    ph = cp.t3 * s2
    pf1 = ph * (2 * dq1 * dq2 + dq2 * dq2) + cp.g4 * s1 + cp.g5 * s12
    pf2 = tau - ph * dq1 * dq1 + cp.g5 * s12
    ddq1 = quotient(pd22 * pf1 - pd12 * pf2, pdet)
    ddq2 = quotient(pd11 * pf2 - pd12 * pf1, pdet)
    return ddq1, ddq2


def closed_loop(th_ctrl: Theta, K, *, th_plant: Theta | None = None, u_max=None, s_min=0.0):
    """The closed-loop field ``(x, r) -> FieldEval`` of the tracking law (docs/method.md).

        e = T(x) − ξ_ref,  w = w_ref + K e,  τ2 = sat((w − β(x)) / α(x)),
        dx/dt = (dq, D⁻¹(q) ((0, τ2) − C(q, dq) dq − G(q)))   (plant in θ_plant, paper (1)–(2)).

    Args:
      th_ctrl: the controller's lumped parameters θ (``model.theta``); any plant whose dynamics
        have the θ-form of paper (2) (the Acrobot, a walker's legs) can be used.
      K: gain, shape (4,); u_max: saturation level [Nm] or None.
      th_plant: the plant's θ (model mismatch), None = th_ctrl.
      s_min: |s(q)| is clamped to at least s_min inside α (0: no guard).
    Returns:
      field(x, r): x a 4-tuple of scalars (q1, q2, dq1, dq2), r a ``Drive`` at the stage time.
    """
    u_max = V.number("u_max", u_max, positive=True, none=True)
    s_min = V.number("s_min", s_min, nonneg=True)
    cc = consts(th_ctrl)
    cp = None if th_plant is None else consts(th_plant)
    return functools.partial(_field, cc, cp, K, u_max, s_min)


def _field(cc, cp, K, u_max, s_min, x, r):
    return _kernel(cc, cp, x, r, K, u_max, s_min)


def _unpack(x):
    return (x[0], x[1], x[2], x[3])


def _as_f64(tree):
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype=jnp.float64), tree)


def _drive_of(xi_ref, w_ref):
    return Drive(jnp.asarray(xi_ref), jnp.asarray(w_ref, dtype=jnp.float64))


def control(ctrl: Params, x, xi_ref, K, u_max=None, w_ref=0.0):
    """The tracking law τ2 = sat((w_ref + K (T(x) − ξ_ref) − β(x)) / α(x)) at one state.

    Args:
      ctrl: the controller's model parameters.
      x: state, shape (4,); xi_ref: ξ_ref(t), shape (4,); K: gain, shape (4,) (u = K e).
      u_max: saturation level [Nm], or None for none; w_ref: feed-forward w_ref(t) (scalar).
    Returns:
      τ2 (scalar). Not guarded near s(q) = 0 (unlike the rollout kernel).
    """
    check_model("ctrl", ctrl)
    x, xi_ref, K = V.vector("x", x, 4), V.vector("xi_ref", xi_ref, 4), V.vector("K", K, 4)
    u_max = V.number("u_max", u_max, positive=True, none=True)
    w_ref = V.number("w_ref", w_ref)
    field = closed_loop(theta(ctrl), jnp.asarray(K), u_max=u_max)
    return field(_unpack(jnp.asarray(x)), _drive_of(xi_ref, w_ref)).tau


def closed_loop_field(
    plant: Params, x, xi_ref, K, *, ctrl: Params | None = None, u_max=None, w_ref=0.0
):
    """dx/dt = dynamics(plant, x, τ2(x)) with τ2 from ``control`` (params ``ctrl``, default plant).

    Args/shapes as ``control``. Returns dx/dt, shape (4,).
    """
    check_model("plant", plant)
    if ctrl is not None:
        check_model("ctrl", ctrl)
    x, xi_ref, K = V.vector("x", x, 4), V.vector("xi_ref", xi_ref, 4), V.vector("K", K, 4)
    u_max = V.number("u_max", u_max, positive=True, none=True)
    w_ref = V.number("w_ref", w_ref)
    th_c = theta(plant if ctrl is None else ctrl)
    th_p = None if ctrl is None else theta(plant)
    field = closed_loop(th_c, jnp.asarray(K), th_plant=th_p, u_max=u_max)
    return jnp.stack(field(_unpack(jnp.asarray(x)), _drive_of(xi_ref, w_ref)).dx)


# --------------------------------------------------------------------------------------------
# The scan over the fixed grid


def node_times(T, cfg: RolloutConfig):
    """The grid t_0 = 0 < t_1 < … < t_N = T of a rollout with settings ``cfg``, shape (N+1,):
    :func:`jaxacro.grids.node_times` with cfg's n_steps, grading and density."""
    V.instance("cfg", cfg, RolloutConfig)
    return grids.node_times(T, cfg.n_steps, grading=cfg.grading, density=cfg.density)


@functools.partial(jax.jit, static_argnames=("method", "sub"))
def _local_errors(plant, K, signal, x0s, t, method: str, sub: int):
    """‖one step − the same interval in ``sub`` steps‖∞ of ``method`` along trajectories.

    Args:
      x0s: initial states (B, 4); t: the grid t_0 … t_n, shape (n + 1,).
    Returns:
      local errors, shape (B, n), of the steps [t_k, t_k+1] started on the solution in ``sub``
      substeps a step.
    """
    tab = TABLEAUX[method]
    plain_field = closed_loop(theta(plant), K)

    field = keep_stage_states(plain_field)  # as in ``_scan``

    def step(x, t0, h):
        rs = [signal.drive(t0 + c * h) for c in tab.inner_nodes]
        x1, _ = erk_step(tab, field, x, field(x, signal.drive(t0)), h, rs, signal.drive(t0 + h))
        return x1

    def coarse_step(x, th):
        # two lanes through one step (one copy of the step in the program): the substeps, and
        # the whole step taken at the first substep (then h = 0 keeps it)
        t0, h = th

        def sub_step(pair, j):
            hs = jnp.stack([h / sub, jnp.where(j == 0, h, 0.0)])
            return jax.vmap(step)(pair, jnp.stack([t0 + j * h / sub, t0]), hs), None

        pair, _ = jax.lax.scan(sub_step, tuple(jnp.stack([v, v]) for v in x), jnp.arange(sub))
        fine = tuple(v[0] for v in pair)
        return fine, jnp.max(jnp.stack([jnp.abs(v[1] - v[0]) for v in pair]))

    def one(x0):
        return jax.lax.scan(coarse_step, _unpack(x0), (t[:-1], jnp.diff(t)))[1]

    return jax.vmap(one)(x0s)


def equidistributing_density(
    plant: Params,
    ref,
    K,
    x0s,
    *,
    method: str = "dop853",
    n_steps: int = 32,
    cells: int = 128,
    sweeps: int = 3,
    sub: int = 16,
):
    """A ``RolloutConfig.density`` whose grid gives every step the same local error.

    A step of order p has local error ≈ C(t) h^(p+1); for a fixed number of steps the sum of
    the local errors is least when they are all alike, h(t) ∝ C(t)^(−1/(p+1)), i.e. step
    density g = C^(1/(p+1)) (de Boor's equidistribution). C is measured along the closed-loop
    rollouts from x0s (worst over them, so that one grid serves the whole batch): each step of
    an n_steps grid against the same interval in ``sub`` steps; ``sweeps`` times, each on the
    grid that equidistributes the previous measurement (the first: uniform).

    Args:
      plant, ref, K: as ``rollout`` (unsaturated, no model mismatch).
      x0s: initial states, shape (B, 4), the hardest of those to be integrated (the worst
        local error decides: e.g. of many draws of the range of initial errors the few with the
        smallest ``Summary.min_abs_s``, near which the closed loop gets fast; not the states of
        a test).
      method: a key of ``integrators.TABLEAUX``; n_steps: steps of the measuring grid.
      cells: M, the number of equal cells of the returned density.
      sweeps: measure-and-equidistribute rounds; sub: substeps of the reference solution.
    Returns:
      g, a tuple of M positive floats (hashable: ``RolloutConfig(density=g)``).
    Raises:
      InputError for bad arguments or when a trajectory from x0s is not finite.
    Source: docs/performance.md §1.
    """
    V.choice("method", method, TABLEAUX)
    n_steps, cells = V.count("n_steps", n_steps), V.count("cells", cells)
    sweeps = V.count("sweeps", sweeps)
    sub = V.count("sub", sub, lo=2)
    x0s = jnp.asarray(V.batch("x0s", x0s))
    K = V.vector("K", K, 4)
    check_model("plant", plant)
    plant, signal = _as_f64((plant, ref))
    K = jnp.asarray(K, dtype=jnp.float64)
    T = float(signal.T)
    p1 = TABLEAUX[method].order + 1
    g = np.ones(cells)
    centres = (np.arange(cells) + 0.5) / cells
    for _ in range(sweeps):
        s = equidistribute(g, n_steps)
        le = np.asarray(_local_errors(plant, K, signal, x0s, jnp.asarray(T * s), method, sub))
        if not np.all(np.isfinite(le)):
            raise InputError("a trajectory from x0s is not finite on the measuring grid")
        h = T * np.diff(s)
        # worst over the trajectories; the floor keeps g > 0 where the error is round-off
        c = np.max(np.maximum(le, 1e-300), axis=0) / h**p1
        g = c[np.clip(np.searchsorted(s, centres) - 1, 0, n_steps - 1)] ** (1.0 / p1)
    return tuple(float(v) for v in g)


def keep_stage_states(field):
    """``field`` with its stage state kept in memory (``fastmath.materialise``), for the
    tableaux with many stages: a stage state x + h Σ a_ij k_j feeds the trigonometry, the errors,
    β and the plant, and XLA would re-derive the combination inside each of those fusions
    (docs/performance.md §2). The velocity components of dx are the kept state's; the
    accelerations are divisions, kept anyway."""

    def kept(x, r):
        x = tuple(materialise(v) for v in x)
        ev = field(x, r)
        return ev._replace(dx=(x[2], x[3]) + ev.dx[2:])

    return kept


def saturation_mode(tau_u, u_max):
    """Saturation mode of the unsaturated torque: −1, 0 or +1."""
    return (tau_u > u_max).astype(jnp.int32) - (tau_u < -u_max).astype(jnp.int32)


def min_abs_s(stages):
    """min |s(q)| over the ``FieldEval`` stages of one step (the ``singular`` flag's quantity)."""
    return functools.reduce(jnp.minimum, [jnp.abs(ev.s) for ev in stages])


def _switch_fraction(ev1, ev_end, u_max):
    """Where in a step the clip switches: the crossing of τ_unsat − (±u_max), linearly
    interpolated between the step's ends; ½ for a double switch (the same mode at both ends)."""
    m0, m1 = saturation_mode(ev1.tau_u, u_max), saturation_mode(ev_end.tau_u, u_max)
    thr = jnp.where(m0 != 0, m0, m1) * u_max
    frac = linear_crossing(ev1.tau_u - thr, ev_end.tau_u - thr)
    return jnp.where((m0 != m1) & (frac > 0) & (frac < 1), frac, 0.5)


def _scan(field, signal: ReferenceSignal, x0, u_max, cfg: RolloutConfig, store: bool):
    """Integrates one trajectory; returns (final values, per-node outputs or None).

    The reference is looked up once for all stage times (outside any ``vmap``). With
    ``cfg.locate_switches`` (and saturation), a step in which the saturation mode changes at a
    stage is redone by ``integrators.rk4_split`` / ``erk_split`` at the switching instant
    (``_switch_fraction``); ``lax.cond`` skips this elsewhere (under ``vmap`` the cond becomes a
    select and both branches are computed: about 3× the cost).
    """
    n_steps, s_min = cfg.n_steps, cfg.s_min
    t_nodes = node_times(signal.T, cfg)
    uniform = cfg.grading == 1.0 and cfg.density is None
    hs = jnp.full((n_steps,), signal.T / n_steps) if uniform else t_nodes[1:] - t_nodes[:-1]
    if cfg.method == "rk4":
        times = stage_times(signal, n_steps) if uniform else None
        if times is None:
            mid = t_nodes[:-1] + 0.5 * hs
            times = jnp.stack([t_nodes[:-1], mid], axis=1).reshape(-1)
            times = jnp.concatenate([times, t_nodes[-1:]])
        drives = jax.vmap(signal.drive)(times)
        at_nodes = jax.tree_util.tree_map(lambda v: v[0::2], drives)
        at_inner = jax.tree_util.tree_map(lambda v: v[1::2], drives)

        def advance(x, ev1, r_inner, r_end, h):
            return rk4_fsal(field, x, ev1, h, r_inner, r_end)

        def redo_split(x, ev1, t0, frac, h):
            return rk4_split(field, signal.drive, x, ev1, t0, h, frac)

    else:
        tab = TABLEAUX[cfg.method]
        nodes = jnp.asarray(tab.inner_nodes)
        field = keep_stage_states(field)

        at_nodes = jax.vmap(signal.drive)(t_nodes)
        at_inner = jax.vmap(jax.vmap(signal.drive))(t_nodes[:-1, None] + nodes[None] * hs[:, None])

        def advance(x, ev1, r_inner, r_end, h):
            rs = [jax.tree_util.tree_map(lambda v, i=i: v[i], r_inner) for i in range(len(nodes))]
            return erk_step(tab, field, x, ev1, h, rs, r_end)

        def redo_split(x, ev1, t0, frac, h):
            return erk_split(tab, field, signal.drive, x, ev1, t0, h, frac)

    locate = cfg.locate_switches and u_max is not None

    def step(carry, inputs):
        x, ev1, flags, peak, min_s = carry
        t0, h, r_inner, r1 = inputs
        x_new, stages = advance(x, ev1, r_inner, r1, h)
        ev_new, abs_s = stages[-1], min_abs_s(stages)
        if locate:
            m0 = saturation_mode(ev1.tau_u, u_max)
            switch = functools.reduce(
                jnp.logical_or, [saturation_mode(ev.tau_u, u_max) != m0 for ev in stages]
            )

            def split():
                frac = _switch_fraction(ev1, ev_new, u_max)
                xs, st = redo_split(x, ev1, t0, frac, h)
                return xs, st[-1], min_abs_s(st)

            x_new, ev_new, abs_s = jax.lax.cond(switch, split, lambda: (x_new, ev_new, abs_s))
        finite = jnp.isfinite(x_new[0] + x_new[1] + x_new[2] + x_new[3])
        new_flags = Flags(
            flags.singular | (abs_s < s_min),
            flags.nonfinite | ~finite,
            flags.fell | (jnp.abs(x_new[0]) >= jnp.pi / 2),
        )
        failed = new_flags.failed
        # freeze at the last good state (and keep its evaluation)
        x_next = tuple(jnp.where(failed, xo, xn) for xo, xn in zip(x, x_new))
        ev_next = jax.tree_util.tree_map(lambda a, b: jnp.where(failed, a, b), ev1, ev_new)
        carry = (
            x_next,
            ev_next,
            new_flags,
            jnp.maximum(peak, jnp.abs(ev1.tau)),
            jnp.fmin(min_s, abs_s),  # fmin: a non-finite stage state leaves it finite
        )
        return carry, ((jnp.stack(x), ev1.tau, jnp.stack(ev1.e)) if store else None)

    x0 = _unpack(x0)
    ev0 = field(x0, jax.tree_util.tree_map(lambda v: v[0], at_nodes))
    no = jnp.zeros((), dtype=bool)
    init = (
        x0,
        ev0,
        Flags(jnp.abs(ev0.s) < s_min, no, no),
        jnp.zeros((), dtype=jnp.float64),
        jnp.abs(ev0.s),
    )
    inputs = (t_nodes[:-1], hs, at_inner, jax.tree_util.tree_map(lambda v: v[1:], at_nodes))
    # Reverse mode recomputes each step from its carry (jax.checkpoint) instead of storing every
    # stage's intermediates: same values, half the cost of a gradient on CPU (the stored
    # residuals were memory traffic), O(n_steps · carry) memory.
    (x_f, ev_f, flags, peak, min_s), ys = jax.lax.scan(
        jax.checkpoint(step, prevent_cse=False), init, inputs
    )
    peak = jnp.maximum(peak, jnp.abs(ev_f.tau))
    return (jnp.stack(x_f), ev_f.tau, jnp.stack(ev_f.e), jnp.stack(ev0.e), flags, peak, min_s), ys


def _rollout(plant, ctrl, signal, K, x0, u_max, cfg: RolloutConfig, save: str):
    """The one code path of ``rollout`` and ``rollout_batch`` (traced arguments only)."""
    th_c = theta(plant if ctrl is None else ctrl)
    th_p = None if ctrl is None else theta(plant)
    field = closed_loop(th_c, K, th_plant=th_p, u_max=u_max, s_min=cfg.s_min)
    store = save == "trajectory"
    (x_f, tau_f, e_f, e0, flags, peak, min_s), ys = _scan(field, signal, x0, u_max, cfg, store)
    if store:
        xs, taus, es = ys
        return Trajectory(
            t=node_times(signal.T, cfg),
            x=jnp.concatenate([xs, x_f[None]]),
            tau=jnp.concatenate([taus, tau_f[None]]),
            e=jnp.concatenate([es, e_f[None]]),
            flags=flags,
        )
    return Summary(
        x_final=x_f,
        e0=e0,
        e_final=e_f,
        x_err_final=jnp.max(jnp.abs(x_f - signal.state(signal.T))),
        x_err_initial=jnp.max(jnp.abs(x0 - signal.state(jnp.zeros_like(signal.T)))),
        peak_tau=peak,
        min_abs_s=min_s,
        flags=flags,
    )


_rollout_jit = kernel_jit(_rollout, static_argnames=("cfg", "save"))


@kernel_jit(static_argnames=("cfg", "save", "batch_plant", "chunk"))
def _rollout_batch_jit(plant, ctrl, signal, K, x0s, u_max, cfg, save, batch_plant, chunk):
    def one(p, x):
        return _rollout(p, ctrl, signal, K, x, u_max, cfg, save)

    if batch_plant:
        args, fn = (plant, x0s), lambda a: one(*a)
    else:
        args, fn = x0s, functools.partial(one, plant)
    if chunk is None or x0s.shape[0] <= chunk:
        return jax.vmap(fn)(args)
    # chunks of a batch run one after the other: each chunk's working set stays in cache
    return jax.lax.map(fn, args, batch_size=chunk)


def check_model(name: str, p) -> None:
    """InputError naming ``name`` unless p is a model of the model layer (``Params``, a
    ``Walker`` or anything with ``to_theta``, ``Theta``): the plant check of every rollout."""
    if not (isinstance(p, (Params, Theta)) or hasattr(p, "to_theta")):
        V.instance(name, p, Params, "a model.Params (or a walker.Walker)")


def _prepare(plant, ref, K, x0, ctrl, u_max, cfg, save, batched=False, batch_plant=False):
    V.instance("cfg", cfg, RolloutConfig)
    V.choice("save", save, SAVE)
    # checked when concrete (u_max may be traced, e.g. under jax.grad)
    u_max = V.number("u_max", u_max, positive=True, none=True)
    V.flag("batch_plant", batch_plant)
    check_model("plant", plant)
    if ctrl is not None:
        check_model("ctrl", ctrl)
    if batch_plant and ctrl is None:
        raise InputError("batch_plant=True needs the controller's nominal model as ctrl")
    if not isinstance(ref, ReferenceSignal):
        V.instance("ref", ref, Reference, "a reference.Reference or a ReferenceSignal")
    f64 = functools.partial(jnp.asarray, dtype=jnp.float64)
    K = f64(V.vector("K", K, 4))
    x0 = f64(V.batch("x0s", x0) if batched else V.vector("x0", x0, 4))
    plant, ctrl, signal = _as_f64((plant, ctrl, ref))
    return plant, ctrl, signal, K, x0, (None if u_max is None else f64(u_max))


def rollout(
    plant: Params,
    ref,
    K,
    x0,
    *,
    cfg: RolloutConfig = DEFAULT,
    u_max=None,
    ctrl: Params | None = None,
    save: str = "trajectory",
):
    """Closed-loop tracking of ``ref`` over [0, T] from x0 (docs/method.md, the rollout; paper §4).

    Args:
      plant: parameters of the simulated Acrobot.
      ref: the reference step (``reference.Reference``) or any ``ReferenceSignal`` (a pytree
        argument: a new reference does not recompile).
      K: gain, shape (4,), w = w_ref + K e with e = ξ − ξ_ref.
      x0: initial state, shape (4,).
      cfg: ``RolloutConfig`` (static): steps, switch location, singularity threshold.
      u_max: saturation ±u_max of τ2 [Nm] (traced: a new value does not recompile), or None.
      ctrl: the controller's model (ξ, α, β); None = ``plant`` (no model mismatch).
      save: ``"trajectory"`` or ``"summary"``.
    Returns:
      ``Trajectory`` (t (N+1,), x (N+1, 4), tau (N+1,), e (N+1, 4), flags) or ``Summary``.
    Differentiable (jax.grad / jax.jacfwd) with respect to K, x0, u_max and the parameters.
    """
    args = _prepare(plant, ref, K, x0, ctrl, u_max, cfg, save)
    return _rollout_jit(*args, cfg=cfg, save=save)


def rollout_batch(
    plant: Params,
    ref,
    K,
    x0s,
    *,
    cfg: RolloutConfig = DEFAULT,
    u_max=None,
    ctrl: Params | None = None,
    save: str = "trajectory",
    batch_plant: bool = False,
    chunk: int | None = DEFAULT_CHUNK,
):
    """``rollout`` under ``jax.vmap`` over initial states x0s, shape (B, 4), jit-compiled once.

    With ``batch_plant=True`` every leaf of ``plant`` has shape (B,) as well (model-mismatch
    sweeps; pass the nominal model as ``ctrl``). Batches larger than ``chunk`` (static; None:
    never) run as consecutive vmapped chunks of that size (``lax.map``): the same results, and
    each chunk's working set stays in cache (``experiments.benchmark``). Returns the
    ``Trajectory`` or ``Summary`` with a leading axis B on every field (t: (B, N+1)). A batch of
    trajectories takes O(B N) memory: for large batches save the summary.
    """
    chunk = V.count("chunk", chunk, none=True)
    args = _prepare(plant, ref, K, x0s, ctrl, u_max, cfg, save, True, batch_plant)
    return _rollout_batch_jit(*args, cfg=cfg, save=save, batch_plant=batch_plant, chunk=chunk)


def initial_state(ref: Reference, delta=(0.2, 0.2)):
    """The paper's test case: q(0) = q_ref(0), dq(0) = dq_ref(0)·(1 + δ) (paper §4).

    Args:
      delta: relative velocity errors, shape (2,) or (B, 2).
    Returns:
      x0, shape (4,) or (B, 4).
    """
    V.instance("ref", ref, Reference)
    delta = V.array("delta", delta)
    if delta.ndim not in (1, 2) or delta.shape[-1] != 2:
        raise InputError(f"delta must have shape (2,) or (B, 2), got {V.show(delta)}")
    delta = jnp.asarray(delta, dtype=jnp.float64)
    x_ref0 = ref.x[0]
    dq = jnp.broadcast_to(x_ref0[2:], delta.shape) * (1.0 + delta)
    q = jnp.broadcast_to(x_ref0[:2], delta.shape)
    return jnp.concatenate([q, dq], axis=-1)
