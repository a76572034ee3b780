"""The fast walking kernel: the hybrid closed loop over many steps on the fused closed-loop field,
DOP853 on a fixed grid, the touchdown located on DOP853's dense output; docs/performance.md §5.

Within a step the tracking controller runs on a clock that restarts at every impact (as in
``jaxacro.walking``, docs/walking.md §9):

    e = T(x) − ξ_ref(t),   w = w_ref(t) + K e,   τ = sat_{u_max}((w − β(x))/α(x)),

integrated by Dormand–Prince's 8th-order formula (``integrators.DOP853``, 12 evaluations a step)
on one fixed grid over [0, t_max T] (uniform, or equidistributing a step density, as
``rollout.equidistribute``). Because the clock restarts at each impact, the reference drives
ξ_ref, w_ref at every stage time are the same for every trajectory and every walking step: they
are computed once per call. The field is ``rollout.closed_loop`` (the controller in the gait
walker's θ, the plant in the simulated walker's θ) on 4-tuples of batch arrays: the whole batch
is one elementwise computation (no ``vmap`` in the hot loop), so that batch-level conditionals
can skip work no trajectory needs.

The guard (SPEC §11): touchdown is the first downward zero of

    g(q) = max(h(q), step_min − x_sw(q)),   h = l (cos q1 + cos(q1 + q2)),
    x_sw = l (sin q1 + sin(q1 + q2)),

step_min = 0.1 · 2 l sin a by default. A grid step with g > 0 at its start and g ≤ 0 at its end
holds it; after the scan that step is recomputed with DOP853's three extra stages and its 7th-order
continuous extension (Hairer, Nørsett & Wanner I §II.6; the coefficients of scipy's
``dop853_coefficients``), on which each branch of g is solved by Newton (to ~1e-13 s); the last
update t_c = t̃ − b(t̃)/ḃ(t̃) carries the implicit-function derivative. Then ``impact.impact_full``,
the relabelling and the validity checks (F_y > 0, lift-off), with the sticky flags of
``walking.WalkResult``.

Saturation: the clip makes the field only Lipschitz. A grid step in which the saturation mode
changes between stages is redone as two DOP853 steps split at the switching instant
(``integrators.erk_split``), located by secant iterations on τ_unsat − (±u_max) at the end of a
DOP853 sub-step (the first guess is the linear crossing between the step's ends, as in
``rollout``). Only grid steps in which some trajectory of the batch switches pay for it
(a batch-level ``lax.cond``).

Work skipped: the grid is scanned in chunks of ``HybridConfig.chunk`` steps, each under a
batch-level ``lax.cond`` on "some trajectory is still integrating" (not yet landed, not failed,
alive), so the continuation past the batch's last touchdown costs nothing.

Gradients: trajectories that have landed, failed or died are integrated from the gait's own
state x_ref(t_k) instead of their frozen state (the inputs are masked before the step, not only
the outputs: the double-``where``), the touchdown of a trajectory without one is located on the
gait's own landing step, and Newton's divisions are guarded. A trajectory that blows up *inside*
a grid step (near s = 0) is covered too: each grid step is computed once without derivatives,
which decides the lanes whose result is used, and again with the derivatives of its inputs, of
the gain and of the plant zeroed on the other lanes (``_lane_mask``: where(keep, v,
stop_gradient(v)); XLA merges the two computations), so that no 0 · ∞ reaches a reverse-mode
gradient. A trajectory's gradient is that of the steps it completed (a lane that fails in its
first step has a zero gradient w.r.t. its start). Each grid step is recomputed from its carry in
the backward pass (``jax.checkpoint``). Gradients w.r.t. the gait (the reference) are not masked.

Guard dips inside a grid step: a landing at step_min with the swing foot ~1e-4 m below the
ground can make g ≤ 0 for less than a grid step (g > 0 again at the next node). Each grid step
therefore also samples the cubic Hermite interpolants of both branches of g (their values and
rates at the two nodes, ~1e-9 m accurate) at ``_DIP_SAMPLES`` points (``_dips``), and
``_locate`` brackets the first zero between samples of the dense output before Newton. A dip
shorter than one sample (~0.3 ms) is still missed (docs/performance.md §5).

Not done here: the guard of ``jaxacro.impact`` (written in parallel, merged by the lead) has the
same semantics as ``_guard_branches``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..fastmath import kernel_jit, sincos
from ..grids import check_density as _check_density
from ..grids import equidistribute
from ..integrators import DOP853, erk_step, linear_crossing
from ..integrators import combine as _combine
from ..model import theta
from ..rollout import Drive, closed_loop
from ..rollout import keep_stage_states as _keep_stage_states
from ..rollout import min_abs_s as _min_abs_s
from ..rollout import saturation_mode as _mode
from . import impact
from .gait import Gait, w_ref
from .records import Flags, StepNodes, WalkResult
from .walker import Walker

__all__ = [
    "HybridConfig",
    "ReferenceTable",
    "reference_table",
    "grid_fractions",
    "walk",
    "walk_batch",
    "dense_output",
    "dense_eval",
]

# DOP853's continuous extension (Hairer, Nørsett & Wanner I, §II.6; scipy's
# scipy/integrate/_ivp/dop853_coefficients.py): 3 extra stages after the 13 of a step (the 12 and
# the end evaluation), and the 4 rows of D that give the polynomial's upper coefficients.
_C_EXTRA = (0.1, 0.2, 0.7777777777777778)
_A_EXTRA = (
    (0.056167502283047954, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25350021021662483, -0.2462390374708025,
     -0.12419142326381637, 0.15329179827876568, 0.00820105229563469, 0.007567897660545699,
     -0.008298),
    (0.03183464816350214, 0.0, 0.0, 0.0, 0.0, 0.028300909672366776, 0.053541988307438566,
     -0.05492374857139099, 0.0, 0.0, -0.00010834732869724932, 0.0003825710908356584,
     -0.00034046500868740456, 0.1413124436746325),
    (-0.42889630158379194, 0.0, 0.0, 0.0, 0.0, -4.697621415361164, 7.683421196062599,
     4.06898981839711, 0.3567271874552811, 0.0, 0.0, 0.0, -0.0013990241651590145,
     2.9475147891527724, -9.15095847217987),
)  # fmt: skip
_D = (
    (-8.428938276109013, 0.0, 0.0, 0.0, 0.0, 0.5667149535193777, -3.0689499459498917,
     2.38466765651207, 2.117034582445028, -0.871391583777973, 2.2404374302607883,
     0.6315787787694688, -0.08899033645133331, 18.148505520854727, -9.194632392478356,
     -4.436036387594894),
    (10.427508642579134, 0.0, 0.0, 0.0, 0.0, 242.28349177525817, 165.20045171727028,
     -374.5467547226902, -22.113666853125306, 7.733432668472264, -30.674084731089398,
     -9.332130526430229, 15.697238121770845, -31.139403219565178, -9.35292435884448,
     35.81684148639408),
    (19.985053242002433, 0.0, 0.0, 0.0, 0.0, -387.0373087493518, -189.17813819516758,
     527.8081592054236, -11.57390253995963, 6.8812326946963, -1.0006050966910838,
     0.7777137798053443, -2.778205752353508, -60.19669523126412, 84.32040550667716,
     11.99229113618279),
    (-25.69393346270375, 0.0, 0.0, 0.0, 0.0, -154.18974869023643, -231.5293791760455,
     357.6391179106141, 93.40532418362432, -37.45832313645163, 104.0996495089623,
     29.8402934266605, -43.53345659001114, 96.32455395918828, -39.17726167561544,
     -149.72683625798564),
)  # fmt: skip

_TAB = DOP853
_INNER = _TAB.inner_nodes


@dataclasses.dataclass(frozen=True)
class HybridConfig:
    """Static settings of the fast walking kernel (hashable; jit treats it as static).

    n_steps: DOP853 steps over [0, t_max · T] (the grid of every walking step).
    max_steps: walking steps N simulated; t_max: touchdown must come before t_max · T.
    s_min: |s(q)| below it at a stage is 'singular' (controller's model).
    step_min: the guard's minimum step length [m]; None: 0.1 · 2 l sin a of the gait.
    record_nodes: also return τ and |s(q)| at the grid nodes (``walking.StepNodes``, M = n_steps).
    chunk: grid steps per chunk skipped by a batch-level ``lax.cond`` once no trajectory of
      the batch is still integrating (n_steps must be a multiple of it).
    density: a step density on equal cells of t / (t_max T) (``rollout.equidistribute``), or
      None for the uniform grid.
    switch_iters: secant iterations that locate a saturation switch (with u_max).
    newton_iters: Newton iterations on the dense output for each branch of the guard.
    reference_sub: DOP853 steps of the reference table (:class:`ReferenceTable`) per grid step.
    """

    n_steps: int = 80
    max_steps: int = 10
    t_max: float = 1.5
    s_min: float = 1e-3
    step_min: float | None = None
    record_nodes: bool = False
    chunk: int = 4
    density: tuple | None = None
    switch_iters: int = 3
    newton_iters: int = 6
    reference_sub: int = 4

    def __post_init__(self):
        for name in (
            "n_steps",
            "max_steps",
            "chunk",
            "switch_iters",
            "newton_iters",
            "reference_sub",
        ):
            v = getattr(self, name)
            low = 0 if name == "switch_iters" else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise InputError(f"{name} must be an integer ≥ {low}, got {v!r}")
        if self.n_steps % self.chunk:
            raise InputError(f"n_steps = {self.n_steps} must be a multiple of chunk = {self.chunk}")
        if not (math.isfinite(float(self.t_max)) and float(self.t_max) > 1.0):
            raise InputError(f"t_max must be a finite number > 1, got {self.t_max!r}")
        if not (float(self.s_min) > 0):
            raise InputError(f"s_min must be positive, got {self.s_min!r}")
        if self.step_min is not None and not (float(self.step_min) >= 0):
            raise InputError(f"step_min must be ≥ 0 or None, got {self.step_min!r}")
        if self.density is not None:
            object.__setattr__(self, "density", _check_density(self.density))

    def replace(self, **changes) -> HybridConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


def grid_fractions(cfg: HybridConfig) -> np.ndarray:
    """The grid's nodes as fractions of t_max · T, 0 = s_0 < … < s_n = 1 (numpy, trace time)."""
    if cfg.density is None:
        return np.linspace(0.0, 1.0, cfg.n_steps + 1)
    return equidistribute(cfg.density, cfg.n_steps)


# --------------------------------------------------------------------------------------------
# The guard (SPEC §11). The guard helper puts the same semantics into jaxacro.impact; the lead
# makes them one at merge.


def _guard_branches(l, step_min, q1, q2):
    """(h, step_min − x_sw): the two branches of g(q) = max(h, step_min − x_sw) (SPEC §11)."""
    s1, c1 = sincos(q1)
    s12, c12 = sincos(q1 + q2)
    return l * (c1 + c12), step_min - l * (s1 + s12)


def _branches_and_rates(l, step_min, x):
    """(h, step_min − x_sw) and their time derivatives at a state x (4-tuple)."""
    q1, q2, dq1, dq2 = x
    s1, c1 = sincos(q1)
    s12, c12 = sincos(q1 + q2)
    w = dq1 + dq2
    return (l * (c1 + c12), step_min - l * (s1 + s12)), (
        -l * (s1 * dq1 + s12 * w),
        -l * (c1 * dq1 + c12 * w),
    )


_DIP_SAMPLES = 32


def _dips(l, step_min, xa, xb, h):
    """Whether g = max(h, step_min − x_sw) is ≤ 0 somewhere inside a grid step [xa, xb] of
    length h: each branch's cubic Hermite interpolant (values and rates at both ends; error
    ~1e-9 m on the grid) sampled at _DIP_SAMPLES points. Catches a guard zero that comes back
    before the node (a landing at step_min with the foot just below the ground)."""
    (a0, a1), (da0, da1) = _branches_and_rates(l, step_min, xa)
    (b0, b1), (db0, db1) = _branches_and_rates(l, step_min, xb)
    shape = jnp.shape(a0 + b0 + h)
    th = (np.arange(1, _DIP_SAMPLES) / _DIP_SAMPLES).reshape((-1,) + (1,) * len(shape))
    h00, h10 = 2 * th**3 - 3 * th**2 + 1, th**3 - 2 * th**2 + th
    h01, h11 = -2 * th**3 + 3 * th**2, th**3 - th**2
    # the samples on a leading axis (one array operation each, not one per sample)
    a0, a1, da0, da1, b0, b1, db0, db1, h = (
        jnp.broadcast_to(v, shape)[None] for v in (a0, a1, da0, da1, b0, b1, db0, db1, h)
    )
    hj = h00 * a0 + h10 * h * da0 + h01 * b0 + h11 * h * db0
    dj = h00 * a1 + h10 * h * da1 + h01 * b1 + h11 * h * db1
    return jnp.any(jnp.maximum(hj, dj) <= 0, axis=0)


def _guard(l, step_min, q1, q2):
    """g(q) = max(h(q), step_min − x_sw(q)); touchdown is its first downward zero."""
    h, d = _guard_branches(l, step_min, q1, q2)
    return jnp.maximum(h, d)


# --------------------------------------------------------------------------------------------
# DOP853 steps with dense output on batches


def _where(c, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(c, u, v), a, b)


def dense_output(fld, drive, x, ev1, t0, h):
    """One DOP853 step with its 7th-order continuous extension.

    Args:
      fld: the field ``(x, Drive) -> FieldEval`` (4-tuples of arrays).
      drive: ``drive(t) -> Drive`` for an array of times.
      x, ev1: the state at t0 and ``fld(x, drive(t0))``; t0, h: the step (arrays).
    Returns:
      (x(t0 + h), stages, coeffs): the 12 evaluations of the step (the last at the new state)
      and the 7 coefficient 4-tuples F_0…F_6 of y(θ) (``dense_eval``), scipy's Dop853DenseOutput.
    """
    x1, stages = erk_step(_TAB, fld, x, ev1, h, [drive(t0 + c * h) for c in _INNER], drive(t0 + h))
    ks = [ev1.dx] + [ev.dx for ev in stages]
    for row, c in zip(_A_EXTRA, _C_EXTRA):
        ks.append(fld(_combine(x, h, row, ks), drive(t0 + c * h)).dx)
    delta = tuple(b - a for a, b in zip(x, x1))
    f0, f1 = ev1.dx, stages[-1].dx
    coeffs = [
        delta,
        tuple(h * a - d for a, d in zip(f0, delta)),
        tuple(2 * d - h * (a + b) for d, a, b in zip(delta, f0, f1)),
    ]
    zero = tuple(jnp.zeros_like(v) for v in x)
    coeffs += [_combine(zero, h, row, ks) for row in _D]
    return x1, stages, coeffs


def dense_eval(x, coeffs, th):
    """y(θ) = x + F_0 θ + F_1 θ(1−θ) + … (scipy's Horner-like form), θ = (t − t0)/h."""

    def one(x0, *fs):
        y = jnp.zeros_like(x0 * th)
        for i, f in enumerate(reversed(fs)):
            y = (y + f) * (th if i % 2 == 0 else 1.0 - th)
        return x0 + y

    return tuple(one(x[i], *[c[i] for c in coeffs]) for i in range(4))


def _newton_root(branch, th0, iters):
    """θ with branch(θ) = 0 by Newton from θ0 (fixed iterations; no gradient)."""

    def step(th, _):
        b, db = jax.jvp(branch, (th,), (jnp.ones_like(th),))
        db = jnp.where(jnp.abs(db) > 1e-300, db, 1.0)
        return jnp.clip(th - b / db, -0.5, 1.5), None

    th, _ = jax.lax.scan(step, th0, None, length=iters)
    return jax.lax.stop_gradient(th)


# --------------------------------------------------------------------------------------------
# The reference as a smooth signal of time


class ReferenceTable(NamedTuple):
    """The gait's reference ODE x_ref' = f(x_ref, (w_ref(t) − β)/α) from x_ref(0) = g.x0,
    integrated by DOP853 on a uniform grid over [0, t_max T] with its dense output: x_ref(t) at
    any t to ~1e-12, smooth inside each step (the gait's stored Hermite grid is only C¹: its
    jumps in ξ_ref'' hold an 8th-order method to ~1e-6 on coarse steps, docs/performance.md §5).

    x: node states (M, 4); coeffs: dense coefficients (7, 4, M); h: the step; w_coeffs: w_ref's.
    """

    x: jax.Array
    coeffs: jax.Array
    h: jax.Array
    w_coeffs: jax.Array
    th: object  # the gait walker's θ (model.Theta)

    def _field(self):
        return _keep_stage_states(closed_loop(self.th, jnp.zeros(4, self.x.dtype)))

    def state(self, t):
        """x_ref(t), a 4-tuple of arrays of t's shape (t clipped to the table)."""
        m = self.x.shape[0]
        t = jnp.asarray(t)
        i = jnp.clip(jnp.floor(t / self.h), 0, m - 1).astype(jnp.int32)
        th = jnp.clip(t / self.h - i, 0.0, 1.0)
        x0 = tuple(self.x[i, j] for j in range(4))
        cs = [tuple(self.coeffs[k, j, i] for j in range(4)) for k in range(7)]
        return dense_eval(x0, cs, th)

    def drive(self, t):
        """Drive(ξ_ref(t), w_ref(t)) with ξ_ref = T(x_ref(t)); xi has the component axis first."""
        t = jnp.asarray(t)
        x = self.state(t)
        zero = jnp.zeros_like(t)
        xi = self._field()(x, Drive(jnp.stack([zero] * 4), w_ref(self.w_coeffs, t))).e
        return Drive(jnp.stack(xi), w_ref(self.w_coeffs, t))


def reference_table(g: Gait, t_end, n: int) -> ReferenceTable:
    """The :class:`ReferenceTable` of the gait over [0, t_end] in n DOP853 steps."""
    th = theta(g.walker)
    h = t_end / n
    tab0 = ReferenceTable(
        x=g.x0[None], coeffs=jnp.zeros((7, 4, 1)), h=h, w_coeffs=g.w_coeffs, th=th
    )
    fld = tab0._field()

    def drive(t):
        return Drive(jnp.zeros((4,) + jnp.shape(t)), w_ref(g.w_coeffs, t))

    def step(x, k):
        t0 = k * h
        ev1 = fld(x, drive(t0))
        x1, _, coeffs = dense_output(fld, drive, x, ev1, t0, h)
        return x1, (jnp.stack(x), jnp.stack([jnp.stack(c) for c in coeffs]))

    x0 = tuple(g.x0[j] for j in range(4))
    _, (xs, cs) = jax.lax.scan(step, x0, jnp.arange(n, dtype=g.x0.dtype))
    return tab0._replace(x=xs, coeffs=jnp.moveaxis(cs, 0, -1))


# --------------------------------------------------------------------------------------------
# One walking step of a batch


class _Ctx(NamedTuple):
    """What every walking step of one call shares (computed once)."""

    t_nodes: jax.Array  # (n+1,)
    hs: jax.Array  # (n,)
    at_nodes: Drive  # xi (n+1, 4), w (n+1,)
    at_inner: Drive  # xi (n, m, 4), w (n, m)
    x_ref: jax.Array  # (n+1, 4)
    ev_ref: object  # FieldEval at x_ref(t_k), leaves (n+1, 1) or (n+1, B)
    l: jax.Array  # plant leg length, () or (B,)
    step_min: jax.Array
    u_max: jax.Array | None
    params: tuple  # (K as a 4-tuple, the plant's θ or None): what field_of differentiates
    field_of: object  # params -> the closed-loop field (masked per lane by _grid_step)


def _sub_step(fld, drive, x, ev1, t0, dt, t_end):
    """One DOP853 step of length dt from (x, ev1) at t0, its drives from ``drive``; the end drive
    at t_end (None: t0 + dt). Returns (x(t0 + dt), its 12 evaluations)."""
    t_end = t0 + dt if t_end is None else t_end
    return erk_step(_TAB, fld, x, ev1, dt, [drive(t0 + c * dt) for c in _INNER], drive(t_end))


def _switch_split(fld, drive, x, ev1, ev_end, t0, h, u_max, iters, pieces=2):
    """The saturation switch inside the DOP853 step [t0, t0 + h] from (x, ev1), and that step
    redone as two steps split there, in one ``fori_loop`` of iters + pieces rounds, each one
    DOP853 sub-step (one sub-step in the compiled program, not iters + pieces):

    - rounds i < iters locate the switch: θ from the linear crossing of τ_unsat − (±u_max)
      between the step's ends (ev1, ev_end), then secant iterations on its value at the end of
      the sub-step [t0, t0 + θh]; θ ∈ (0, 1), ½ where none is bracketed;
    - round iters is the first piece [t0, t0 + θh], round iters + 1 the second [t0 + θh, t0 + h]
      (``pieces=1``: the first only).

    Returns (θ, x at the end of the last piece, the evaluation there, min |s| over the stages of
    the pieces, x and the evaluation at the split)."""
    m0, m1 = _mode(ev1.tau_u, u_max), _mode(ev_end.tau_u, u_max)
    thr = jnp.where(m0 != 0, m0, m1) * u_max
    p0 = ev1.tau_u - thr
    fr = linear_crossing(p0, ev_end.tau_u - thr)
    ok = (m0 != m1) & (fr > 0) & (fr < 1)
    fr = jnp.where(ok, fr, 0.5)
    shape = jnp.broadcast_shapes(jnp.shape(fr), jnp.shape(h), jnp.shape(x[0]))

    def lanes(tree):
        return jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, shape), tree)

    def body(i, c):
        a, pa, fr, xs, evs, xa, eva, smin = c
        secant, first = i < iters, i == iters
        th = jnp.where(secant | ok, fr, 0.5)  # the located θ once the secant is done
        h1 = th * h
        ta = t0 + h1
        x_a, ev_a = _where(i <= iters, (x, ev1), (xs, evs))  # the second piece from the first's end
        before = secant | first
        xb, st = _sub_step(
            fld,
            drive,
            x_a,
            ev_a,
            jnp.where(i <= iters, t0, ta),
            jnp.where(before, h1, h - h1),
            jnp.where(before, ta, t0 + h),
        )
        pb = st[-1].tau_u - thr
        den = jnp.where(pb != pa, pb - pa, 1.0)
        new = fr - pb * (fr - a) / den
        new = jnp.where((pb != pa) & (new > 1e-6) & (new < 1 - 1e-6), new, fr)
        a, pa, fr = _where(secant, (fr, pb, new), (a, pa, th))
        m = _min_abs_s(st)
        smin = jnp.where(first, m, jnp.minimum(smin, m))
        xa, eva = _where(first, (xb, st[-1]), (xa, eva))
        return lanes((a, pa, fr, xb, st[-1], xa, eva, smin))

    zero = jnp.zeros(shape, jnp.result_type(fr))
    init = lanes((zero, p0, fr, x, ev1, x, ev1, zero))
    _, _, fr, xb, evb, xa, eva, smin = jax.lax.fori_loop(0, iters + pieces, body, init)
    return jnp.where(ok, fr, 0.5), xb, evb, smin, xa, eva


def _switches(ev1, stages, u_max):
    m0 = _mode(ev1.tau_u, u_max)
    return functools.reduce(jnp.logical_or, [_mode(ev.tau_u, u_max) != m0 for ev in stages])


def _advance(fld, drive, ctx: _Ctx, cfg: HybridConfig, x_in, ev_in, active, inp):
    """The DOP853 grid step of the batch from (x_in, ev_in): (x1, the FieldEval at x1, min |s|
    over its stages), redone as two steps split at the switch where the saturation switches."""
    _, t0, h, r_inner, r_end, _, _ = inp
    rs = [jax.tree_util.tree_map(lambda v, i=i: v[i], r_inner) for i in range(len(_INNER))]
    x1, stages = erk_step(_TAB, fld, x_in, ev_in, h, rs, r_end)
    ev_new, abs_s = stages[-1], _min_abs_s(stages)
    if ctx.u_max is not None:
        switch = _switches(ev_in, stages, ctx.u_max) & active

        def split():
            t0b = jnp.broadcast_to(t0, switch.shape)
            hb = jnp.broadcast_to(h, switch.shape)
            _, xs, ev_s, abs_s_s, _, _ = _switch_split(
                fld, drive, x_in, ev_in, ev_new, t0b, hb, ctx.u_max, cfg.switch_iters
            )
            return _where(switch, (xs, ev_s, abs_s_s), (x1, ev_new, abs_s))

        x1, ev_new, abs_s = jax.lax.cond(jnp.any(switch), split, lambda: (x1, ev_new, abs_s))
    return x1, ev_new, abs_s


def _lane_mask(keep, tree):
    """tree's leaves broadcast to the lanes (shape of keep), their value unchanged and their
    derivative zeroed on the lanes where keep is False: where(keep, v, stop_gradient(v)). The
    cotangent of such a lane stops here, whatever the computation after it (0 · ∞ included)."""
    sg = jax.lax.stop_gradient

    def one(v):
        v = jnp.broadcast_to(v, keep.shape)
        return jnp.where(keep, v, sg(v))

    return jax.tree_util.tree_map(one, tree)


def _grid_step(drive, ctx: _Ctx, cfg: HybridConfig, carry, inp):
    """One DOP853 grid step of the batch with flags, touchdown detection and records.

    The step is computed twice (XLA merges the two: the values are the same): without
    derivatives, which decides the lanes whose result is used (``on``: integrating, finite, not
    flagged, no touchdown), and with derivatives on those lanes only (the inputs, the gain and the
    plant masked by :func:`_lane_mask`, the double-``where``): a lane that blows up inside the
    step (near s = 0) sends no 0 · ∞ into a reverse-mode gradient (docs/performance.md §5)."""
    x, ev1, gv, active, bad, land_k, land_x, peak, scuff = carry
    k, _, _, _, _, xr, evr = inp
    # double-where: lanes not integrating take the gait's own state (finite, benign), so that
    # nothing non-finite is computed in a branch that is thrown away (NaN-free reverse mode)
    x_in = tuple(jnp.where(active, a, b) for a, b in zip(x, xr))
    ev_in = _where(active, ev1, evr)
    sg = jax.lax.stop_gradient
    x1, ev_new, abs_s = _advance(
        ctx.field_of(sg(ctx.params)), drive, ctx, cfg, sg(x_in), sg(ev_in), active, inp
    )
    finite = jnp.isfinite(x1[0] + x1[1] + x1[2] + x1[3])
    x1 = tuple(jnp.where(finite, a, b) for a, b in zip(x1, sg(x_in)))
    g1 = _guard(ctx.l, ctx.step_min, x1[0], x1[1])
    dip = _dips(ctx.l, ctx.step_min, sg(x_in), x1, inp[2])
    touch = active & (gv > 0) & ((g1 <= 0) | dip) & finite
    new_bad = jnp.stack([jnp.abs(x1[0]) >= jnp.pi / 2, abs_s < cfg.s_min, ~finite])
    bad = bad | (active[None] & ~touch[None] & new_bad)
    land_k = jnp.where(touch, k, land_k)
    land_x = tuple(jnp.where(touch, a, b) for a, b in zip(x_in, land_x))
    on = active & ~touch & ~jnp.any(bad, axis=0)
    # the step again, differentiated on the lanes that go on only
    x1, ev_new, _ = _advance(
        ctx.field_of(_lane_mask(on, ctx.params)),
        drive,
        ctx,
        cfg,
        _lane_mask(on, x_in),
        _lane_mask(on, ev_in),
        active,
        inp,
    )
    peak = jnp.where(on, jnp.maximum(peak, jnp.abs(ev_new.tau)), peak)
    hgt, dist = _guard_branches(ctx.l, ctx.step_min, x1[0], x1[1])
    scuff = jnp.where(on & (dist > 0), jnp.maximum(scuff, -hgt), scuff)
    rec = None
    if cfg.record_nodes:
        rec = (jnp.where(on, ev_new.tau, 0.0), on, jnp.where(on, jnp.abs(ev_new.s), 0.0))
    carry = (
        tuple(jnp.where(on, a, b) for a, b in zip(x1, x)),
        _where(on, ev_new, ev1),
        jnp.where(on, g1, gv),
        on,
        bad,
        land_k,
        land_x,
        peak,
        scuff,
    )
    return carry, rec


def _locate(fld, drive, ctx: _Ctx, cfg: HybridConfig, land_k, land_x, landed):
    """(t_c, x⁻, touchdown height) of the landing grid step of each trajectory, on the dense
    output of the DOP853 (sub)step that holds the guard's zero (SPEC §11)."""
    # the gait's own landing step stands in for trajectories without a touchdown (benign inputs)
    k_gait = int(np.searchsorted(grid_fractions(cfg), 1.0 / cfg.t_max, side="right") - 1)
    k = jnp.where(landed, land_k, k_gait)
    xr = ctx.x_ref[k_gait]
    x = tuple(jnp.where(landed, a, xr[i]) for i, a in enumerate(land_x))
    t0, h = ctx.t_nodes[k], ctx.hs[k]
    ev1 = fld(x, drive(t0))
    if ctx.u_max is not None:
        x1, stages = erk_step(
            _TAB, fld, x, ev1, h, [drive(t0 + c * h) for c in _INNER], drive(t0 + h)
        )
        switch = _switches(ev1, stages, ctx.u_max)
        fr, _, _, _, xa, eva = _switch_split(
            fld, drive, x, ev1, stages[-1], t0, h, ctx.u_max, cfg.switch_iters, pieces=1
        )
        fr = jnp.where(switch, fr, 1.0)  # xa, eva: used only where the step switches (in_b)
        # the zero is in the second sub-step if g > 0 at the split and no dip in the first
        dip_a = _dips(ctx.l, ctx.step_min, x, xa, fr * h)
        in_b = switch & (_guard(ctx.l, ctx.step_min, xa[0], xa[1]) > 0) & ~dip_a
        x = _where(in_b, xa, x)
        ev1 = _where(in_b, eva, ev1)
        t0, h = jnp.where(in_b, t0 + fr * h, t0), jnp.where(in_b, h - fr * h, fr * h)
    _, _, coeffs = dense_output(fld, drive, x, ev1, t0, h)

    def state(th):
        return dense_eval(x, coeffs, th)

    def branch(i):
        return lambda th: _guard_branches(ctx.l, ctx.step_min, *state(th)[:2])[i]

    # the first sample θ_j of the dense output with g ≤ 0 (the end if none) brackets the zero;
    # the n + 1 samples on a leading axis (one array operation each, not one per sample)
    n = _DIP_SAMPLES
    lanes = jnp.shape(h)
    th_s = jnp.broadcast_to(
        (np.arange(n + 1) / n).reshape((-1,) + (1,) * len(lanes)), (n + 1,) + lanes
    )
    x_s = tuple(jnp.broadcast_to(v, lanes)[None] for v in x)
    c_s = [tuple(jnp.broadcast_to(v, lanes)[None] for v in c) for c in coeffs]
    l_s = jnp.broadcast_to(ctx.l, lanes)[None]
    samples = _guard_branches(l_s, ctx.step_min, *dense_eval(x_s, c_s, th_s)[:2])
    below = jnp.maximum(*samples)[1:] <= 0
    first = jnp.where(jnp.any(below, axis=0), jnp.argmax(below, axis=0) + 1, n).astype(jnp.int32)

    def pick(j, i):
        return jnp.take_along_axis(samples[i], j[None], axis=0)[0]

    th_a = (first - 1) / n
    roots = []
    for i in range(2):
        ba, bb = pick(first - 1, i), pick(first, i)
        guess = th_a + jnp.clip(linear_crossing(ba, bb), 0.0, 1.0) / n
        th = _newton_root(branch(i), guess, cfg.newton_iters)
        roots.append(jnp.where(ba > 0, th, -1.0))
    use_h = roots[0] >= roots[1]
    th = jnp.where(use_h, roots[0], roots[1])

    def active_branch(t):
        return jnp.where(use_h, branch(0)(t), branch(1)(t))

    b, db = jax.jvp(active_branch, (th,), (jnp.ones_like(th),))
    db = jax.lax.stop_gradient(jnp.where(jnp.abs(db) > 1e-300, db, 1.0))
    th_c = th - b / db  # implicit function theorem: dθ = −∂b/∂p / ḃ
    x_minus = state(th_c)
    return (
        t0 + h * th_c,
        jnp.stack(x_minus, axis=-1),
        _guard_branches(ctx.l, ctx.step_min, x_minus[0], x_minus[1])[0],
    )


def _walk_step(fld, drive, ctx: _Ctx, cfg: HybridConfig, impact_fn, x_plus, alive):
    """One walking step of the batch from the post-impact states x_plus (B, 4)."""
    B = x_plus.shape[0]
    xr0 = ctx.x_ref[0]
    x0 = tuple(jnp.where(alive, x_plus[:, i], xr0[i]) for i in range(4))
    r0 = jax.tree_util.tree_map(lambda v: v[0], ctx.at_nodes)
    ev0 = fld(x0, r0)
    ev0 = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (B,)), ev0)
    g0 = _guard(ctx.l, ctx.step_min, x0[0], x0[1])
    zf = jnp.zeros((B,))
    bad0 = jnp.stack([jnp.abs(x0[0]) >= jnp.pi / 2, jnp.abs(ev0.s) < cfg.s_min, zf != zf])
    active0 = alive & ~jnp.any(bad0, axis=0)
    bad0 = bad0 & alive[None]
    carry = (
        x0,
        ev0,
        jnp.broadcast_to(g0, (B,)),
        active0,
        bad0,
        jnp.full((B,), -1, dtype=jnp.int32),
        x0,
        jnp.where(active0, jnp.abs(ev0.tau), 0.0),
        zf,
    )
    n, c = cfg.n_steps, cfg.chunk
    inputs = (
        jnp.arange(n, dtype=jnp.int32),
        ctx.t_nodes[:-1],
        ctx.hs,
        ctx.at_inner,
        jax.tree_util.tree_map(lambda v: v[1:], ctx.at_nodes),
        ctx.x_ref[:-1],
        jax.tree_util.tree_map(lambda v: v[:-1], ctx.ev_ref),
    )
    chunks = jax.tree_util.tree_map(lambda v: v.reshape((n // c, c) + v.shape[1:]), inputs)
    body = jax.checkpoint(functools.partial(_grid_step, drive, ctx, cfg), prevent_cse=False)
    rec_zero = (
        (jnp.zeros((c, B)), jnp.zeros((c, B), bool), jnp.zeros((c, B)))
        if cfg.record_nodes
        else None
    )

    def run(cr, ch):
        return jax.lax.scan(body, cr, ch)

    def chunk(cr, ch):
        # skip the chunk when no trajectory of the batch is still integrating
        return jax.lax.cond(jnp.any(cr[3]), run, lambda a, _: (a, rec_zero), cr, ch)

    carry, rec = jax.lax.scan(chunk, carry, chunks)
    _, _, _, _, bad, land_k, land_x, peak, scuff = carry
    landed = land_k >= 0
    t_c, x_minus, h_minus = _locate(fld, drive, ctx, cfg, land_k, land_x, landed)
    r = impact_fn(x_minus)
    tau_minus = fld(tuple(x_minus[:, i] for i in range(4)), drive(t_c)).tau
    good = landed & jnp.all(jnp.isfinite(r.x_plus), axis=-1) & jnp.isfinite(t_c)
    bad_impact = landed & ((r.impulse[:, 1] <= 0) | (r.lift_off[:, 1] <= 0) | ~good)
    anybad = jnp.any(bad, axis=0)
    ok = good & ~bad_impact & ~anybad & alive
    status = jnp.concatenate(
        [bad, jnp.stack([alive & ~landed & ~anybad, bad_impact & alive])], axis=0
    )
    peak = jnp.where(landed, jnp.maximum(peak, jnp.abs(tau_minus)), peak)
    landing = jnp.where(ok, jnp.maximum(-h_minus, 0.0), 0.0)  # below the ground at step_min
    x_next = jnp.where(ok[:, None], r.x_plus, x_plus)
    nodes = None
    if cfg.record_nodes:
        tau_n, on_n, s_n = (v.reshape((n, B)) for v in rec)
        on0 = active0
        nodes = StepNodes(
            tau=jnp.concatenate([jnp.where(on0, ev0.tau, 0.0)[None], tau_n]).T,
            active=jnp.concatenate([on0[None], on_n]).T,
            abs_s=jnp.concatenate([jnp.where(on0, jnp.abs(ev0.s), 0.0)[None], s_n]).T,
        )
    return (
        x_next,
        jnp.where(ok, t_c, 0.0),
        jnp.where(alive, peak, 0.0),
        jnp.where(alive, scuff, 0.0),
        landing,
        jnp.where(ok[:, None], r.impulse, 0.0),
        ok,
        status,
        nodes,
    )


def _context(
    g: Gait, field_of, params, table: ReferenceTable, cfg: HybridConfig, plant, u_max
) -> _Ctx:
    s = grid_fractions(cfg)
    t_nodes = (cfg.t_max * g.T) * jnp.asarray(s)
    hs = t_nodes[1:] - t_nodes[:-1]
    d = table.drive(t_nodes)
    at_nodes = Drive(d.xi.T, d.w)  # (n+1, 4): one row a node, sliced by the scan
    inner = t_nodes[:-1, None] + jnp.asarray(_INNER)[None] * hs[:, None]
    d = table.drive(inner)
    at_inner = Drive(jnp.moveaxis(d.xi, 0, -1), d.w)  # (n, m, 4)
    x_ref = jnp.stack(table.state(t_nodes), axis=-1)
    xr = tuple(x_ref[:, i][:, None] for i in range(4))
    ev_ref = field_of(params)(xr, Drive(at_nodes.xi.T[:, :, None], at_nodes.w[:, None]))
    step_min = 0.2 * g.walker.l * jnp.sin(g.a) if cfg.step_min is None else cfg.step_min
    return _Ctx(
        t_nodes=t_nodes,
        hs=hs,
        at_nodes=at_nodes,
        at_inner=at_inner,
        step_min=jnp.asarray(step_min),
        x_ref=x_ref,
        ev_ref=ev_ref,
        l=plant.l,
        u_max=u_max,
        params=params,
        field_of=field_of,
    )


def _walk_impl(g: Gait, K, x0s, u_max, cfg: HybridConfig, plant) -> WalkResult:
    dt = g.x0.dtype
    x0s = jnp.asarray(x0s, dtype=dt)
    K = jnp.asarray(K, dtype=dt)
    u = None if u_max is None else jnp.asarray(u_max, dtype=dt)
    B = x0s.shape[0]
    th_p = None if plant is None else theta(plant)
    plant = g.walker if plant is None else plant
    th_c = theta(g.walker)

    def field_of(params):
        K_, th_ = params
        return _keep_stage_states(closed_loop(th_c, K_, th_plant=th_, u_max=u, s_min=cfg.s_min))

    params = (tuple(K[i] for i in range(4)), th_p)
    fld = field_of(params)
    table = reference_table(g, cfg.t_max * g.T, cfg.n_steps * cfg.reference_sub)
    drive = table.drive
    ctx = _context(g, field_of, params, table, cfg, plant, u)
    axes = jax.tree_util.tree_map(lambda v: 0 if jnp.ndim(v) else None, plant)
    impact_fn = jax.vmap(impact.impact_full, in_axes=(axes, 0))
    impact_fn = functools.partial(impact_fn, plant)

    def step(c, i):
        x, alive, first = c
        x_next, t_c, peak, scuff, land, F, ok, status, nodes = _walk_step(
            fld, drive, ctx, cfg, impact_fn, x, alive
        )
        first = jnp.where((first < 0) & status, i, first)
        if nodes is not None:
            nodes = nodes._replace(active=nodes.active & alive[:, None])
        return (x_next, ok, first), (x_next, t_c, peak, scuff, land, F, ok, nodes)

    c0 = (x0s, jnp.ones((B,), bool), jnp.full((5, B), -1, dtype=jnp.int32))
    (_, _, first), (xs, tcs, peaks, scuffs, lands, Fs, oks, nodes) = jax.lax.scan(
        step, c0, jnp.arange(cfg.max_steps, dtype=jnp.int32)
    )
    sw = lambda v: jnp.swapaxes(v, 0, 1)  # noqa: E731  (steps, B, ...) -> (B, steps, ...)
    return WalkResult(
        x_plus=jnp.concatenate([x0s[:, None], sw(xs)], axis=1),
        t_touchdown=sw(tcs),
        peak_tau=sw(peaks),
        scuff=sw(scuffs),
        landing_depth=sw(lands),
        impulse=sw(Fs),
        completed=sw(oks),
        steps_survived=jnp.sum(oks.astype(jnp.int32), axis=0),
        flags=Flags(*first),
        nodes=None if nodes is None else jax.tree_util.tree_map(sw, nodes),
    )


_walk_jit = kernel_jit(_walk_impl, static_argnames=("cfg",))


def _check(x0s, batched: bool, cfg):
    if not isinstance(cfg, HybridConfig):
        raise InputError(f"cfg must be a HybridConfig, got {type(cfg).__name__}")
    want = 2 if batched else 1
    if jnp.ndim(x0s) != want or jnp.shape(x0s)[-1] != 4:
        shape = "(B, 4)" if batched else "(4,)"
        raise InputError(f"x0 must have shape {shape}, got {jnp.shape(x0s)}")


def walk_batch(
    g: Gait, K, x0s, u_max=None, cfg: HybridConfig = HybridConfig(), plants: Walker | None = None
) -> WalkResult:
    """The hybrid closed loop for ``cfg.max_steps`` steps from the post-impact states x0s.

    Args:
      g: the gait (controller's model ``g.walker``); K: gain (4,); x0s: states (B, 4).
      u_max: torque limit [Nm] (traced) or None (no saturation).
      cfg: :class:`HybridConfig` (static).
      plants: the simulated walker(s): None (``g.walker``), a Walker with scalar leaves (one
        plant for all) or leaves of shape (B,) (one per trajectory; model mismatch).
    Returns:
      ``walking.WalkResult`` with a leading batch axis on every field (nodes: (B, N, n_steps+1)
      with ``cfg.record_nodes``). docs/performance.md §5.
    """
    _check(x0s, True, cfg)
    return _walk_jit(g, K, x0s, u_max, cfg, plants)


def walk(
    g: Gait, K, x0, u_max=None, cfg: HybridConfig = HybridConfig(), plant: Walker | None = None
) -> WalkResult:
    """``walk_batch`` of one start x0 (4,) (a batch of 1); the same result fields unbatched."""
    _check(x0, False, cfg)
    r = _walk_jit(g, K, jnp.asarray(x0)[None], u_max, cfg, plant)
    return jax.tree_util.tree_map(lambda v: v[0], r)
