"""The disturbed hybrid walk: sampled control with a zero-order hold and the disturbances of
SPEC §13 (``jaxacro.disturbances``); docs/robustness.md §2.

Within a step the clock restarts at every impact (the contact triggers a sample); the state is
sampled at t_k = k / f_c of the step's clock and the controller of docs/walking.md §9 (the fused
formulas of ``rollout.closed_loop``, the gait's nominal walker) gives, once per sample,

    ỹ_k = (q(t_k), q̇(t_k) + σ_v n_k),   y_k = y_{k−1} + a (ỹ_k − y_{k−1})  (y_0 = ỹ_0 each step)
    τ_cmd,k = sat_{±u_max}((w_ref(t_k) + K (T(y_k) − ξ_ref(t_k)) − β(y_k)) / α(y_k))
    τ_r,k = τ_r,k−1 + k_resp (τ_cmd,k − τ_r,k−1)                       (τ_r,−1 = τ_ref(0))
    τ_k = τ_r,k−d  (τ_ref(t_k) while k − d is before the run's start) + σ_τ n'_k,

held over [t_k, t_k+1). Each hold interval is a smooth piece of the plant with the torque held:
``n_sub`` classical RK4 steps (the fewest of length ≤ ``cfg.h_max``). The guard g(q) =
max(h(q) − h_k, step_min − x_sw(q)) (SPEC §11, h_k the footfall height) is tested at the end of
every RK4 step; the first downward zero is located on the step's cubic Hermite interpolant, then
the impact map and the relabelling start the next step (the new stance foot is the origin). The
response filter and the delay line carry across impacts, in samples. A push P at push_time of
step push_step splits the RK4 step that holds it: q̇ ← q̇ + D(q)⁻¹ J_hip(q)ᵀ (P, 0) (D, J_hip
the plant's, the stance foot pinned). Noise comes from keys split per (trajectory, step, sample).

With ``cfg.continuous`` (f_c = ∞) the controller acts at every RK4 stage instead (the walk of
``walking.walk``, RK4 with ``n_per_step`` steps per T), with the same guard, push and terrain.

Flags as ``walking.walk`` (the step where each first tripped, −1 never): fell (|q1| ≥ π/2),
singular (|s(q)| < s_min at an RK4 node), nonfinite, no_touchdown (none before t_max · T),
bad_impact (F_y ≤ 0 or no lift-off). A flagged trajectory is frozen.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import integrators
from ..errors import InputError
from ..fastmath import kernel_jit, sincos
from ..rollout import Drive, closed_loop, plant_accel
from ..rollout import consts as _consts
from . import impact
from .disturbances import Disturbance, sample_noise, step_key
from .gait import Gait, gait_torque, gait_xi, w_ref
from .records import Flags, scan_steps
from .walker import Walker

__all__ = ["SampledConfig", "SampledResult", "walk_sampled", "walk_sampled_batch", "push_jump"]


@dataclasses.dataclass(frozen=True)
class SampledConfig:
    """Static settings of the disturbed walk (hashable; jit treats it as static).

    max_steps: steps N; t_max: touchdown must come before t_max · T; s_min: |s(q)| below it is
    'singular'; h_max: longest RK4 step inside a hold interval [s]; continuous: f_c = ∞ (the
    controller at every stage); n_per_step: RK4 steps per T of the continuous walk; noise: draw
    the per-sample noise (off: σ's ignored, no random numbers drawn); delay_max: the longest
    delay in samples the delay line holds.
    """

    max_steps: int = 30
    t_max: float = 1.5
    s_min: float = 1e-3
    h_max: float = 1e-3
    continuous: bool = False
    n_per_step: int = 256
    noise: bool = False
    delay_max: int = 0

    def __post_init__(self):
        for name in ("max_steps", "n_per_step"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.delay_max, bool) or not isinstance(self.delay_max, int):
            raise InputError(f"delay_max must be an integer ≥ 0, got {self.delay_max!r}")
        if self.delay_max < 0:
            raise InputError(f"delay_max must be an integer ≥ 0, got {self.delay_max!r}")
        if not (self.h_max > 0 and self.t_max > 1 and self.s_min > 0):
            raise InputError(
                f"need h_max > 0, t_max > 1, s_min > 0; got {self.h_max}, {self.t_max}, "
                f"{self.s_min}"
            )
        if self.continuous and (self.noise or self.delay_max):
            raise InputError("noise and delay need a finite control rate (continuous=False)")


class SampledResult(NamedTuple):
    """One disturbed walk (batched: a leading batch axis on every field).

    Fields:
      x_plus: post-impact states, x_plus[0] the start, shape (N+1, 4).
      t_touchdown: touchdown time of each step on its clock [s], shape (N,).
      peak_tau: max |applied τ| of each step [Nm], shape (N,).
      impulse: (F_x, F_y) of each impact [N s], shape (N, 2).
      completed: step n ended in a valid impact, shape (N,) bool.
      steps_survived: completed steps (int).
      flags: ``walking.Flags`` (the step where each tripped, −1: never).
      push_applied: the push was applied (False also when its step touched down first).
      samples: controller samples taken over the run (int; 0 for the continuous walk).
    """

    x_plus: jax.Array
    t_touchdown: jax.Array
    peak_tau: jax.Array
    impulse: jax.Array
    completed: jax.Array
    steps_survived: jax.Array
    flags: Flags
    push_applied: jax.Array
    samples: jax.Array


def push_jump(plant: Walker, q, P):
    """Δq̇ = D(q)⁻¹ J_hip(q)ᵀ (P, 0): a horizontal impulse P [N s] on the hip, the stance foot
    pinned (J_hip = ∂hip/∂q = l [[cos q1, 0], [−sin q1, 0]]), shape (2,) (docs/robustness.md §2)."""
    th = plant.to_theta()
    c2 = jnp.cos(q[1])
    d11 = th.theta1 + th.theta2 + 2 * th.theta3 * c2
    d12 = th.theta2 + th.theta3 * c2
    det = d11 * th.theta2 - d12 * d12
    f = plant.l * jnp.cos(q[0]) * P / det
    return jnp.stack([th.theta2 * f, -d12 * f])


def _trig(q1, q2):
    s1, c1 = sincos(q1)
    s2, c2 = sincos(q2)
    return s1, c1, s2, c2, s1 * c2 + c1 * s2, c1 * c2 - s1 * s2


def _guard(l, x, ground, step_min):  # noqa: E741
    """g = max(h − h_k, step_min − x_sw) (SPEC §11), component-wise."""
    s1, c1, _, _, s12, c12 = _trig(x[0], x[1])
    return jnp.maximum(l * (c1 + c12) - ground, step_min - l * (s1 + s12))


def _locate_guard(w: Walker, x0, f0, x1, f1, t0, h, step_min, ground, iters: int = 8):
    """(t_c, x(t_c)): the first downward zero of g = max(h − ground, step_min − x_sw) inside
    [t0, t0 + h] on the cubic Hermite interpolant through (x0, f0), (x1, f1), given
    g(x0) > 0 ≥ g(x1): the later of the roots of the branches that were positive at t0 (each by
    Newton from the secant guess). The guard branch's ``impact.locate_guard`` does the same (and
    differentiates it); this one is here until that lands."""

    def state_at(t):
        return integrators.hermite(x0, f0, x1, f1, h, (t - t0) / h)

    def height(t):
        return impact.swing_height(w, state_at(t)[:2]) - ground

    def behind(t):
        return step_min - impact.swing_ahead(w, state_at(t)[:2])

    def root(phi):
        p0, p1 = phi(t0), phi(t0 + h)

        def step(t, _):
            v, dv = jax.jvp(phi, (t,), (jnp.ones_like(t),))
            return jnp.clip(t - v / jnp.where(dv == 0, 1.0, dv), t0, t0 + h), None

        guess = t0 + h * jnp.clip(p0 / jnp.where(p0 == p1, 1.0, p0 - p1), 0.0, 1.0)
        return jnp.where(p0 > 0, jax.lax.scan(step, guess, None, length=iters)[0], t0)

    t_c = jnp.maximum(root(height), root(behind))
    return t_c, state_at(t_c)


class _Ctx(NamedTuple):
    """What the loop body needs (closed over): gait, gain, fields and the run's numbers."""

    g: Gait
    d: Disturbance
    ctrl: object  # closed_loop field of the controller (nominal model)
    loop: object  # closed_loop field controller + plant (the continuous walk)
    cp: object  # plant constants
    step_min: jax.Array
    H: jax.Array  # hold interval (continuous: the RK4 step)
    n_sub: jax.Array  # RK4 steps per hold interval
    h: jax.Array  # RK4 step
    n_max: jax.Array  # RK4 steps before t_max · T
    tau_pre: jax.Array  # τ_ref(k/f_c), k = 0 … delay_max (the delay line before the start)


def _drive(g: Gait, t):
    return Drive(gait_xi(g, t), w_ref(g.w_coeffs, t))


def _plant_field(cp, tau):
    def field(x, t):
        s1, _, s2, c2, s12, _ = _trig(x[0], x[1])
        return (x[2], x[3]) + plant_accel(cp, s1, s2, c2, s12, x[2], x[3], tau)

    return field


def _field(c: _Ctx, cfg: SampledConfig, tau_hold):
    if cfg.continuous:
        return lambda x, t: c.loop(x, _drive(c.g, t)).dx
    return _plant_field(c.cp, tau_hold)


def _sample(c: _Ctx, cfg: SampledConfig, x, k, key, ctl):
    """The controller at sample k of step step_i: (τ applied, new controller state)."""
    tau_r, buf, ydq, n_samples = ctl
    t_k = k * c.H
    d = c.d
    dq = (x[2], x[3])
    tau_noise = 0.0
    if cfg.noise:
        n = sample_noise(key, k)
        dq = (dq[0] + d.velocity_sigma * n[0], dq[1] + d.velocity_sigma * n[1])
        tau_noise = d.torque_sigma * n[2]
    first = k == 0
    ydq = tuple(jnp.where(first, m, y + d.velocity_alpha * (m - y)) for m, y in zip(dq, ydq))
    tau_cmd = c.ctrl((x[0], x[1]) + ydq, _drive(c.g, t_k)).tau
    tau_r = tau_r + d.k_resp * (tau_cmd - tau_r)
    applied = tau_r
    if cfg.delay_max:
        buf = jnp.concatenate([buf[1:], tau_r[None]])
        old = buf[cfg.delay_max - jnp.clip(d.delay, 0, cfg.delay_max)]
        # before the run's start (only in the first step: k < delay ≤ delay_max): τ_ref(t_k)
        applied = jnp.where(jnp.isnan(old), c.tau_pre[jnp.minimum(k, cfg.delay_max)], old)
    return applied + tau_noise, (tau_r, buf, ydq, n_samples + 1)


def _piece(c: _Ctx, cfg, field, x, t0, h, ground):
    """One RK4 piece [t0, t0 + h]: (x1 (the old x where not finite), touch, new flags (3,))."""
    x1 = integrators.rk4_step(field, x, t0, h)
    finite = jnp.isfinite(x1[0] + x1[1] + x1[2] + x1[3])
    x1 = tuple(jnp.where(finite, a, b) for a, b in zip(x1, x))
    l = c.d.plant.l  # noqa: E741
    g0, g1 = _guard(l, x, ground, c.step_min), _guard(l, x1, ground, c.step_min)
    touch = (g0 > 0) & (g1 <= 0) & finite
    s1 = c.ctrl(x1, Drive(jnp.zeros(4), jnp.zeros(()))).s
    new_bad = jnp.stack([jnp.abs(x1[0]) >= jnp.pi / 2, jnp.abs(s1) < cfg.s_min, ~finite])
    return x1, touch, ~touch & new_bad


def _one_step(c: _Ctx, cfg: SampledConfig, x_plus, step_i, ctl, pushed, alive):
    """One step from the post-impact state: (x_next, t_c, peak, F, ok, status (5,), ctl, pushed).

    The loop runs over RK4 steps j (hold interval k = j // n_sub, piece m = j % n_sub); the one
    that holds the push instant is cut there (``mid``: the next iteration finishes it). A
    trajectory that already failed (``alive`` False) does not iterate: under ``vmap`` the loop
    ends when every live lane has landed or failed."""
    ground = c.d.terrain[step_i]
    x0 = tuple(x_plus[i] for i in range(4))
    push_here = step_i + 1 == c.d.push_step
    tp = c.d.push_time
    key = step_key(c.d.key, step_i) if cfg.noise else None

    def cond(s):
        j, _, _, landed, bad = s[:5]
        return alive & (j < c.n_max) & ~landed & ~jnp.any(bad)

    def body(s):
        j, mid, x, landed, bad, seg, peak, tau_hold, ctl, pushed = s
        k, m = j // c.n_sub, j % c.n_sub
        t_nom = k * c.H + m * c.h
        t0 = jnp.where(mid, tp, t_nom)
        t_end = t_nom + c.h
        if not cfg.continuous:
            tau_new, ctl_new = _sample(c, cfg, x, k, key, ctl)
            at = (m == 0) & ~mid
            tau_hold = jnp.where(at, tau_new, tau_hold)
            ctl = jax.tree_util.tree_map(lambda a, b: jnp.where(at, a, b), ctl_new, ctl)
            peak = jnp.where(at, jnp.maximum(peak, jnp.abs(tau_hold)), peak)
        field = _field(c, cfg, tau_hold)
        cut = push_here & ~pushed & (tp > t0) & (tp <= t_end)
        t1 = jnp.where(cut, tp, t_end)
        x1, touch, new_bad = _piece(c, cfg, field, x, t0, t1 - t0, ground)
        seg = jax.tree_util.tree_map(
            lambda o, n: jnp.where(touch, n, o), seg, (x, x1, t0, t1 - t0, tau_hold)
        )
        keep = ~touch & ~jnp.any(new_bad)
        x = tuple(jnp.where(keep, a, b) for a, b in zip(x1, x))
        kick = cut & keep
        dv = push_jump(c.d.plant, x[:2], c.d.push_impulse)
        x = (x[0], x[1], x[2] + jnp.where(kick, dv[0], 0.0), x[3] + jnp.where(kick, dv[1], 0.0))
        if cfg.continuous:
            tau_end = c.loop(x, _drive(c.g, t1)).tau
            peak = jnp.where(keep, jnp.maximum(peak, jnp.abs(tau_end)), peak)
        mid = kick & (tp < t_end)
        j = jnp.where(mid, j, j + 1)
        return (j, mid, x, landed | touch, bad | new_bad, seg, peak, tau_hold, ctl, pushed | kick)

    zero = jnp.zeros((), jnp.float64)
    seg0 = (x0, x0, zero, zero, zero)
    peak0 = jnp.abs(c.loop(x0, _drive(c.g, zero)).tau) if cfg.continuous else zero
    no = jnp.array(False)
    s0 = (jnp.int32(0), no, x0, no, jnp.zeros(3, bool), seg0, peak0, zero, ctl, pushed)
    _, _, x_end, landed, bad, seg, peak, _, ctl, pushed = jax.lax.while_loop(cond, body, s0)

    xa, xb, ta, ha, tau_seg = seg
    field = _field(c, cfg, tau_seg)
    fa, fb = field(xa, ta), field(xb, ta + ha)
    t_c, x_minus = _locate_guard(
        c.d.plant,
        jnp.stack(xa),
        jnp.stack(fa),
        jnp.stack(xb),
        jnp.stack(fb),
        ta,
        jnp.where(ha > 0, ha, 1.0),
        c.step_min,
        ground,
    )
    r = impact.impact_full(c.d.plant, x_minus)
    good = landed & jnp.all(jnp.isfinite(r.x_plus)) & jnp.isfinite(t_c)
    bad_impact = landed & ((r.impulse[1] <= 0) | (r.lift_off[1] <= 0) | ~good)
    ok = good & ~bad_impact & ~jnp.any(bad)
    x_next = jnp.where(ok, r.x_plus, jnp.stack(x_end))
    status = jnp.concatenate([bad, jnp.stack([~landed & ~jnp.any(bad), bad_impact])])
    # the flag order of walking.Flags: fell, singular, nonfinite, no_touchdown, bad_impact
    t_c = jnp.where(ok, t_c, 0.0)
    F = jnp.where(ok, r.impulse, 0.0)
    return x_next, t_c, peak, F, ok, status, ctl, pushed


def _clock(g: Gait, d: Disturbance, cfg: SampledConfig) -> dict:
    """The fields H, n_sub, h, n_max of the walk's context: the hold H [s] of the command, the
    n_sub RK4 steps of h = H / n_sub in each hold (h ≤ cfg.h_max), and n_max, the RK4 steps of
    one walking step at most (t_max · T); the continuous walk holds nothing (H = h = T /
    n_per_step, one RK4 step per update)."""
    if cfg.continuous:
        h = g.T / cfg.n_per_step
        n_max = jnp.int32(int(round(cfg.t_max * cfg.n_per_step)))
        return {"H": h, "n_sub": jnp.int32(1), "h": h, "n_max": n_max}
    H = 1.0 / d.rate_hz
    n_sub = jnp.maximum(jnp.ceil(H / cfg.h_max - 1e-9), 1).astype(jnp.int32)
    h = H / n_sub
    n_max = jnp.ceil(cfg.t_max * g.T / h - 1e-9).astype(jnp.int32)
    return {"H": H, "n_sub": n_sub, "h": h, "n_max": n_max}


def _walk(g: Gait, K, x0, d: Disturbance, u_max, step_min, cfg: SampledConfig) -> SampledResult:
    f64 = functools.partial(jnp.asarray, dtype=jnp.float64)
    K, x0, u = f64(K), f64(x0), f64(u_max)
    th_c = g.walker.to_theta()
    th_p = d.plant.to_theta()
    ctrl = closed_loop(th_c, K, u_max=u, s_min=cfg.s_min)
    loop = closed_loop(th_c, K, th_plant=th_p, u_max=u, s_min=cfg.s_min)
    clock = _clock(g, d, cfg)
    ks = jnp.arange(cfg.delay_max + 1, dtype=jnp.float64)
    tau_pre = jax.vmap(lambda k: gait_torque(g, k * clock["H"]))(ks) if cfg.delay_max else ks
    c = _Ctx(
        g=g,
        d=d,
        ctrl=ctrl,
        loop=loop,
        cp=_consts(th_p),
        step_min=f64(step_min),
        tau_pre=tau_pre,
        **clock,
    )
    buf0 = jnp.full(cfg.delay_max + 1, jnp.nan) if cfg.delay_max else jnp.zeros(0)
    ctl0 = (g.tau[0], buf0, (x0[2], x0[3]), jnp.int32(0))

    def step(x, i, extra, alive):
        ctl, pushed = extra
        x_next, t_c, peak, F, ok, status, ctl_new, pushed_new = _one_step(
            c, cfg, x, i, ctl, pushed, alive
        )
        ok = ok & alive
        ctl = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), ctl_new, ctl)
        pushed = jnp.where(alive, pushed_new, pushed)
        outs = {
            "t_touchdown": jnp.where(ok, t_c, 0.0),
            "peak_tau": jnp.where(alive, peak, 0.0),
            "impulse": jnp.where(ok, F, 0.0),
        }
        return x_next, ok, status, (ctl, pushed), outs

    extra0 = (ctl0, jnp.array(False))
    walked, outs, (ctl, pushed) = scan_steps(step, x0, cfg.max_steps, extra0)
    return SampledResult(**walked, **outs, push_applied=pushed, samples=ctl[3])


@kernel_jit(static_argnames=("cfg",))
def walk_sampled(
    g: Gait, K, x0, d: Disturbance, u_max=jnp.inf, step_min=0.0, cfg=SampledConfig()
) -> SampledResult:
    """The disturbed hybrid walk of one trajectory (module docstring; docs/robustness.md §2).

    Args:
      g: the gait (its walker is the controller's model); K: gain (4,), u = K e.
      x0: the post-impact start (4,); d: the :class:`~jaxacro.disturbances.Disturbance`.
      u_max: torque limit of the command [Nm] (inf: none); step_min: the guard's step_min [m].
      cfg: :class:`SampledConfig` (static).
    Returns:
      :class:`SampledResult`.
    """
    return _walk(g, K, x0, d, u_max, step_min, cfg)


@kernel_jit(static_argnames=("cfg", "batch_d"))
def walk_sampled_batch(
    g: Gait,
    K,
    x0s,
    d: Disturbance,
    u_max=jnp.inf,
    step_min=0.0,
    cfg=SampledConfig(),
    batch_d: bool = True,
) -> SampledResult:
    """``walk_sampled`` vmapped over starts x0s (B, 4), over the gains when K has shape (B, 4)
    (one design per row), and with batch_d over the disturbance (every leaf of d with a leading
    axis B: one record per trajectory)."""
    Ks = K if jnp.ndim(K) == 2 else jnp.broadcast_to(jnp.asarray(K), (x0s.shape[0], 4))
    if batch_d:
        return jax.vmap(lambda k, x, dd: _walk(g, k, x, dd, u_max, step_min, cfg))(Ks, x0s, d)
    return jax.vmap(lambda k, x: _walk(g, k, x, d, u_max, step_min, cfg))(Ks, x0s)
