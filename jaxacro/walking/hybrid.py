"""The hybrid closed loop over many steps: RK4 within a step, touchdown inside the RK4 step, the
impact, the relabelling, the next step; docs/walking.md §9.

Within a step the tracking controller of the paper runs on a clock that restarts at every
impact:

    e = T(x) − ξ_ref(t),   w = w_ref(t) + K e,   τ = sat_{u_max}((w − β(x))/α(x)),

with ξ_ref(t) from the gait's Hermite grid. When touchdown comes after T, the controller keeps
tracking the continuation of the reference ODE past T (stored on the gait's grid up to 1.5 T).
The guard is that of docs/walking.md §3: the first RK4 step on which
g = max(h, step_min − x_sw) changes sign from positive to non-positive holds the touchdown (the
swing foot at or below the ground and at least step_min ahead of the stance foot); it is located
on that step's Hermite interpolant (``impact.locate_guard``), then the impact map and the
relabelling give the next step's initial state. Dips of the swing foot below the ground nearer
than step_min are scuffs (the walker goes on; the deepest is recorded), and a foot that reaches
step_min below the ground lands there (its depth is recorded).

Per trajectory, sticky flags record the step at which they tripped (−1: never): fell (the hip
at or below the stance foot's height, |q1| ≥ π/2), singular (|s(q)| < s_min), nonfinite,
no_touchdown (none before 1.5 T), bad_impact (F_y ≤ 0 or the old stance foot does not lift
off). After a flag the trajectory is frozen; no NaN leaves the rollout. ``walk`` handles one
trajectory; batch with ``jax.vmap`` or ``walk_batch``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import coords, integrators
from .. import validate as V
from ..errors import InputError
from ..fastmath import kernel_jit
from ..model import dynamics
from . import impact, kernel
from .gait import Gait, gait_state, gait_xi, reference_torque_of, w_ref
from .kernel import HybridConfig
from .records import Flags, StepNodes, WalkResult, scan_steps
from .walker import Walker

__all__ = [
    "GaitSignal",
    "WalkConfig",
    "Flags",
    "WalkResult",
    "StepNodes",
    "walk",
    "walk_batch",
    "controller_torque",
    "step_min_of",
]


class GaitSignal(NamedTuple):
    """The gait as a ``rollout.ReferenceSignal`` (ξ_ref, w_ref and x_ref of one step), so that
    the single-step rollout ``rollout.rollout(gait.walker, GaitSignal(gait), K, x0)`` tracks it."""

    gait: Gait

    @property
    def T(self):
        return self.gait.T

    def drive(self, t):
        from ..rollout import Drive

        return Drive(gait_xi(self.gait, t), w_ref(self.gait.w_coeffs, t))

    def state(self, t):
        return gait_state(self.gait, t)


@dataclasses.dataclass(frozen=True)
class WalkConfig:
    """Static settings of the multi-step rollout (hashable; jit treats it as static).

    n_per_step: RK4 steps per step duration T; max_steps: steps N simulated; t_max: touchdown
    must come before t_max · T; s_min: |s(q)| below it is 'singular'; record_nodes: also return
    the torque and |s(q)| at every RK4 node (:class:`StepNodes`, for the walking loss of
    docs/walking.md §10); step_min: the guard's minimum step length [m] (docs/walking.md §3),
    None for the gait's default 0.1 · 2 l sin a (``impact.default_step_min``); method: the
    integrator, ``"rk4"`` (this module: n_per_step RK4 steps per T, the guard located on the
    step's Hermite interpolant) or ``"dop853"`` (the fast kernel ``walking.kernel``: DOP853 on
    80 uniform steps over t_max · T, the guard on its dense output, ~30× faster a
    trajectory-step, matched to scipy DOP853 to 1e-7 s / 1e-6; n_per_step unused, nodes and
    scuff at its 81 grid nodes; docs/performance.md §5). Checked on construction (InputError):
    n_per_step, max_steps integers ≥ 1, t_max > 1, s_min ≥ 0 (finite), record_nodes a bool,
    step_min None or finite ≥ 0, method one of METHODS (dop853: s_min > 0).
    """

    n_per_step: int = 256
    max_steps: int = 10
    t_max: float = 1.5
    s_min: float = 1e-3
    record_nodes: bool = False
    step_min: float | None = None
    method: str = "rk4"

    def __post_init__(self):
        set_ = functools.partial(object.__setattr__, self)
        set_("n_per_step", V.count("n_per_step", self.n_per_step))
        set_("max_steps", V.count("max_steps", self.max_steps))
        set_("t_max", V.number("t_max", self.t_max, lo=1.0, open_lo=True))
        set_("s_min", V.number("s_min", self.s_min, nonneg=True))
        set_("record_nodes", V.flag("record_nodes", self.record_nodes))
        set_("step_min", impact.check_step_min(self.step_min))
        V.choice("method", self.method, METHODS)
        if self.method == "dop853" and not self.s_min > 0:
            raise InputError("method 'dop853' needs s_min > 0 (it also bounds α away from 0)")

    def kernel_config(self):
        """The ``kernel.HybridConfig`` of ``method="dop853"`` (its default grid)."""
        return HybridConfig(
            max_steps=self.max_steps,
            t_max=self.t_max,
            s_min=self.s_min,
            step_min=self.step_min,
            record_nodes=self.record_nodes,
        )


METHODS = ("rk4", "dop853")


def controller_torque(g: Gait, K, x, t, u_max):
    """τ = sat((w_ref(t) + K (T(x) − ξ_ref(t)) − β)/α), u_max = inf for no saturation."""
    V.instance("g", g, Gait)
    K, x = V.vector("K", K, 4), V.vector("x", x, 4)
    V.number("t", t)
    V.number("u_max", u_max, positive=True, finite=False)
    e = coords.to_xi(g.walker, x) - gait_xi(g, t)
    tau = reference_torque_of(g.walker, x, w_ref(g.w_coeffs, t) + K @ e)
    return jnp.clip(tau, -u_max, u_max)


def step_min_of(g: Gait, cfg: WalkConfig):
    """The guard's step_min [m]: ``cfg.step_min``, or the gait's default 0.1 · 2 l sin a."""
    if cfg.step_min is None:
        return impact.default_step_min(g.walker, g.a)
    return jnp.asarray(cfg.step_min, dtype=g.x0.dtype)


def _one_step(g: Gait, K, u_max, x_plus, cfg: WalkConfig, w):
    """One step of the plant ``w`` from the post-impact state: (x_next, t_c, peak_tau, scuff,
    landing_depth, F, ok, status, nodes); the controller uses the gait's (nominal) walker."""
    n = cfg.n_per_step
    n_total = int(round(cfg.t_max * n))
    h = g.T / n
    step_min = step_min_of(g, cfg)

    def field(x, t):
        return dynamics(w, x, controller_torque(g, K, x, t, u_max))

    def body(c, k):
        x, f0, landed, bad, seg, peak, scuff = c
        t = k * h
        x1 = integrators.rk4_step(field, x, t, h, f0)
        f1 = field(x1, t + h)
        tau1 = controller_torque(g, K, x1, t + h, u_max)
        active = ~landed & ~jnp.any(bad)
        near = impact.swing_ahead(w, x1[:2]) < step_min
        finite = jnp.all(jnp.isfinite(x1)) & jnp.all(jnp.isfinite(f1))
        x1s = jnp.where(finite, x1, x)
        s1 = coords.singularity(g.walker, x1s[:2])
        new_bad = jnp.stack([jnp.abs(x1s[0]) >= jnp.pi / 2, jnp.abs(s1) < cfg.s_min, ~finite])
        touch = impact.guard_crossed(w, x, f0, x1s, f1, h, step_min) & finite
        landed_now = active & touch
        seg = jax.tree_util.tree_map(
            lambda old, new: jnp.where(landed_now, new, old), seg, (x, f0, x1s, f1, t)
        )
        bad = bad | (active & ~touch & new_bad)
        keep = active & finite & ~landed_now
        peak = jnp.where(active & finite, jnp.maximum(peak, jnp.abs(tau1)), peak)
        depth1 = -impact.swing_height(w, x1[:2])
        scuff = jnp.where(active & near & finite, jnp.maximum(scuff, depth1), scuff)
        x_new = jnp.where(keep, x1s, x)
        f_new = jnp.where(keep, jnp.where(finite, f1, f0), f0)
        rec = None
        if cfg.record_nodes:
            on = active & finite
            rec = (jnp.where(on, tau1, 0.0), on, jnp.where(on, jnp.abs(s1), 0.0))
        return (x_new, f_new, landed | landed_now, bad, seg, peak, scuff), rec

    f0 = field(x_plus, 0.0)
    z = jnp.zeros_like(x_plus)
    seg0 = (z, z, z, z, jnp.zeros((), x_plus.dtype))
    tau0 = controller_torque(g, K, x_plus, 0.0, u_max)
    c0 = (x_plus, f0, jnp.array(False), jnp.zeros(3, bool), seg0, jnp.abs(tau0), jnp.zeros(()))
    (x_end, _, landed, bad, seg, peak, scuff), rec = jax.lax.scan(
        body, c0, jnp.arange(n_total, dtype=x_plus.dtype)
    )
    if cfg.record_nodes:
        s0 = jnp.abs(coords.singularity(g.walker, x_plus[:2]))
        rec = StepNodes(
            *(jnp.concatenate([jnp.atleast_1d(v0), v]) for v0, v in zip((tau0, True, s0), rec))
        )
    xa, fa, xb, fb, t0 = seg
    td = impact.locate_guard(w, xa, fa, xb, fb, t0, h, step_min)
    t_c, x_minus = td.t, td.x
    r = impact.impact_full(w, x_minus)
    good = landed & jnp.all(jnp.isfinite(r.x_plus)) & jnp.isfinite(t_c)
    bad_impact = landed & ((r.impulse[1] <= 0) | (r.lift_off[1] <= 0) | ~good)
    ok = good & ~bad_impact & ~jnp.any(bad)
    x_next = jnp.where(ok, r.x_plus, x_end)
    status = jnp.concatenate([bad, jnp.stack([~landed & ~jnp.any(bad), bad_impact])])
    t_c = jnp.where(ok, t_c, 0.0)
    F = jnp.where(ok, r.impulse, 0.0)
    landing = jnp.where(ok, td.depth, 0.0)
    return x_next, t_c, peak, scuff, landing, F, ok, status, rec


def _check_step_min(g: Gait, cfg: WalkConfig) -> None:
    """cfg.step_min below the gait's step length 2 l sin a (when g holds numbers)."""
    impact.check_step_min(cfg.step_min, g.walker, g.a)


def _check(g, K, x0, u_max, cfg, plant, batched: bool = False):
    """The arguments of ``walk`` / ``walk_batch`` checked (the validation layer; traced values
    pass): InputError naming the argument."""
    V.instance("g", g, Gait, "a gait.Gait (gait.solve_gait)")
    V.instance("cfg", cfg, WalkConfig)
    if plant is not None:
        V.instance("plants" if batched else "plant", plant, Walker)
    K = V.vector("K", K, 4)
    x0 = V.batch("x0s", x0) if batched else V.vector("x0", x0, 4)
    _check_step_min(g, cfg)
    return K, x0, V.number("u_max", u_max, positive=True, none=True)


def walk(
    g: Gait, K, x0, u_max=None, cfg: WalkConfig = WalkConfig(), plant: Walker | None = None
) -> WalkResult:
    """The hybrid closed loop for ``cfg.max_steps`` steps from the post-impact state x0.

    Args:
      g: the gait; K: gain (4,), u = K e; x0: initial state (4,) at the start of a step.
      u_max: torque limit [Nm] > 0, or None (no saturation).
      cfg: static settings (:class:`WalkConfig`).
      plant: the walker that is simulated (dynamics, guard, impact) when it differs from the
        controller's model ``g.walker`` (model mismatch); None: ``g.walker``.
    Returns:
      :class:`WalkResult`.
    Raises:
      InputError for a bad argument (docs/errors.md); traced arguments are not checked.
    """
    K, x0, u_max = _check(g, K, x0, u_max, cfg, plant)
    if cfg.method == "dop853":
        return kernel.walk(g, K, x0, u_max, cfg.kernel_config(), plant)
    return _walk(g, K, x0, u_max, cfg, plant)


@kernel_jit(static_argnames=("cfg",))
def _walk(g: Gait, K, x0, u_max, cfg: WalkConfig, plant: Walker | None) -> WalkResult:
    x0 = jnp.asarray(x0, dtype=g.x0.dtype)
    plant = g.walker if plant is None else plant
    K = jnp.asarray(K, dtype=g.x0.dtype)
    u = jnp.asarray(jnp.inf if u_max is None else u_max, dtype=g.x0.dtype)

    def step(x, i, extra, alive):
        x_next, t_c, peak, scuff, landing, F, ok, status, rec = _one_step(g, K, u, x, cfg, plant)
        ok = ok & alive
        zero = jnp.zeros(())
        outs = {
            "t_touchdown": jnp.where(ok, t_c, zero),
            "peak_tau": jnp.where(alive, peak, zero),
            "scuff": jnp.where(alive, scuff, zero),
            "landing_depth": jnp.where(ok, landing, zero),
            "impulse": jnp.where(ok, F, 0.0),
            "nodes": None if rec is None else rec._replace(active=rec.active & alive),
        }
        return x_next, ok, status, extra, outs

    walked, outs, _ = scan_steps(step, x0, cfg.max_steps)
    return WalkResult(**walked, **outs)


def walk_batch(
    g: Gait, K, x0s, u_max=None, cfg: WalkConfig = WalkConfig(), plants: Walker | None = None
) -> WalkResult:
    """``walk`` vmapped over initial states x0s (B, 4) and, if given, over plants (a Walker
    whose leaves have shape (B,): one perturbed plant per trajectory; scalar leaves: one plant
    for all). InputError for a bad argument, as ``walk``."""
    K, x0s, u_max = _check(g, K, x0s, u_max, cfg, plants, batched=True)
    if plants is not None and not V.traced(x0s):
        shapes = {jnp.shape(v) for v in jax.tree_util.tree_leaves(plants)} - {()}
        if shapes - {(x0s.shape[0],)}:
            raise InputError(
                f"plants' array leaves must have shape ({x0s.shape[0]},) like x0s, got {shapes}"
            )
    if cfg.method == "dop853":
        return kernel.walk_batch(g, K, x0s, u_max, cfg.kernel_config(), plants)
    return _walk_batch(g, K, x0s, u_max, cfg, plants)


@kernel_jit(static_argnames=("cfg",))
def _walk_batch(g: Gait, K, x0s, u_max, cfg: WalkConfig, plants: Walker | None) -> WalkResult:
    """:func:`walk_batch`, compiled."""
    if plants is None:
        return jax.vmap(lambda x: _walk(g, K, x, u_max, cfg, None))(x0s)
    if all(jnp.ndim(v) == 0 for v in jax.tree_util.tree_leaves(plants)):
        return jax.vmap(lambda x: _walk(g, K, x, u_max, cfg, plants))(x0s)
    return jax.vmap(lambda x, p: _walk(g, K, x, u_max, cfg, p))(x0s, plants)
