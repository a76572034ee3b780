"""Closed-loop rollout (docs/method.md, the rollout): kernel vs the core functions, accuracy vs
scipy's solve_ivp (also with a feed-forward w_ref), zero error stays on the reference, saturation
bound, flags, no recompilation, one code path for single and batched runs, the success
criterion, the integrator steps with evaluation reuse, gradients."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import coords, integrators
from jaxacro import reference as R
from jaxacro import rollout as RO
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS, dynamics
from tests.support import closed_loop
from tests.support.table1_gains import GAINS

C256 = RO.RolloutConfig(n_steps=256)
C512 = RO.RolloutConfig(n_steps=512)


@pytest.fixture(scope="module")
def ref(paper_ref):
    return paper_ref  # R.pseudo_passive_step(), built once per session (tests/conftest.py)


def _solve_ivp(ref, K, x0, u_max, w_ref=None):
    """x(T) of the core-function closed loop (tests/support/closed_loop.py), DOP853, rtol 1e-10."""
    return closed_loop.final_state(closed_loop.rhs(ref, K, u_max, w_ref), ref.T, x0)


def test_kernel_matches_core_functions(ref):
    p = DEFAULT_PARAMS
    rng = np.random.default_rng(0)
    K = jnp.asarray(GAINS["prism"])
    for _ in range(20):
        x = ref.x[rng.integers(0, ref.x.shape[0])] + jnp.asarray(rng.normal(0, [0.1, 0.1, 1, 1]))
        xr = R.reference_xi(ref, float(rng.uniform(0, ref.T)))
        a, b = coords.alpha_beta(p, x)
        tau = (K @ (coords.to_xi(p, x) - xr) - b) / a
        np.testing.assert_allclose(RO.control(p, x, xr, K), tau, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(
            RO.control(p, x, xr, K, u_max=3.0), jnp.clip(tau, -3, 3), rtol=1e-12, atol=1e-9
        )
        np.testing.assert_allclose(
            RO.closed_loop_field(p, x, xr, K), dynamics(p, x, tau), rtol=1e-11, atol=1e-8
        )
        # model mismatch: controller on nominal, plant heavier
        plant = p.replace(m2=1.05 * p.m2, I1=0.97 * p.I1)
        np.testing.assert_allclose(
            RO.closed_loop_field(plant, x, xr, K, ctrl=p),
            dynamics(plant, x, tau),
            rtol=1e-11,
            atol=1e-8,
        )


def _final_error(ref, design, u_max, locate=True, n=RO.DEFAULT.n_steps, method="rk4"):
    K = GAINS[design]
    x0 = RO.initial_state(ref, (0.2, 0.2))
    cfg = RO.RolloutConfig(n_steps=n, locate_switches=locate, method=method)
    tr = RO.rollout(DEFAULT_PARAMS, ref, K, x0, cfg=cfg, u_max=u_max)
    assert not bool(tr.flags.failed)
    return np.max(np.abs(np.asarray(tr.x[-1]) - _solve_ivp(ref, K, x0, u_max)))


_FAST = {("box", None), ("box", 10.0), ("h2-sampling", None), ("h2-sampling", 10.0)}


@pytest.mark.parametrize(
    "design, u_max",
    [
        pytest.param(d, u, marks=() if (d, u) in _FAST else pytest.mark.slow)
        for u in (None, 10.0, 25.0)
        for d in GAINS
    ],
)
def test_accuracy_against_solve_ivp(ref, design, u_max):
    """Fixed-step RK4 (default step) vs DOP853 (rtol 1e-10) on the same closed loop, δ = 0.2,
    every design at three levels (the highest and lowest gain unsaturated and at 10 Nm fast).

    Measured: < 1e-9 unsaturated, < 7e-7 saturated with located switches (every design).
    """
    err = _final_error(ref, design, u_max)
    assert err < (1e-8 if u_max is None else 1e-6), err


def test_accuracy_without_switch_location(ref):
    """Plain RK4 through the clip's kinks: low order, still < 1e-4 at the default step."""
    assert _final_error(ref, "box", 10.0, locate=False) < 1e-4


@pytest.mark.parametrize("u_max", [None, 10.0])
def test_zero_error_stays_on_reference(ref, u_max):
    x0s = jnp.broadcast_to(ref.x[0], (len(GAINS), 4))
    for K in GAINS.values():
        tr = RO.rollout_batch(DEFAULT_PARAMS, ref, K, x0s[:1], u_max=u_max)
        x_ref = jax.vmap(lambda t: R.reference_state(ref, t))(tr.t[0])
        assert not bool(tr.flags.failed[0])
        assert float(jnp.max(jnp.abs(tr.x[0] - x_ref))) < 1e-8
        assert float(jnp.max(jnp.abs(tr.e[0]))) < 1e-8
        np.testing.assert_allclose(
            tr.tau[0], ref.tau[:: 4096 // RO.DEFAULT.n_steps], rtol=0, atol=1e-6
        )


def test_saturation_is_respected(ref):
    d = np.random.default_rng(1).uniform(-0.2, 0.2, (16, 2))
    for u_max in (2.0, 10.0):
        tr = RO.rollout_batch(
            DEFAULT_PARAMS, ref, GAINS["box"], RO.initial_state(ref, d), cfg=C512, u_max=u_max
        )
        assert float(jnp.max(jnp.abs(tr.tau))) <= u_max
        assert float(jnp.max(jnp.abs(tr.tau))) == pytest.approx(u_max)  # it does saturate


def test_failures_are_flagged_not_nan(ref):
    """A slow stance leg (δ1 = −0.2) drives the loop to s(q) = 0; a state tipping over falls."""
    x0 = jnp.stack(
        [
            RO.initial_state(ref, (-0.2, 0.15)),
            jnp.array([-1.4, np.pi + 0.5, -8.0, 0.0]),
            RO.initial_state(ref, (0.0, 0.0)),
        ]
    )
    for u_max in (None, 10.0):
        tr = RO.rollout_batch(DEFAULT_PARAMS, ref, GAINS["h2-sampling"], x0, cfg=C512, u_max=u_max)
        assert bool(jnp.all(jnp.isfinite(tr.x))) and bool(jnp.all(jnp.isfinite(tr.tau)))
        assert bool(tr.flags.singular[0]) and bool(tr.flags.failed[0])
        assert bool(tr.flags.fell[1])
        assert not bool(tr.flags.failed[2])
        # sticky freeze: the state stops at the last good one
        assert float(jnp.max(jnp.abs(tr.x[0, -1] - tr.x[0, -2]))) == 0.0
    s = RO.rollout_batch(
        DEFAULT_PARAMS, ref, GAINS["h2-sampling"], x0, cfg=C512, u_max=10.0, save="summary"
    )
    np.testing.assert_array_equal(s.flags.failed, tr.flags.failed)
    assert float(s.min_abs_s[0]) < RO.DEFAULT.s_min


def test_no_recompilation(ref):
    """Changing K, x0, u_max (value), the plant values or the reference never recompiles."""
    p = DEFAULT_PARAMS
    x0 = RO.initial_state(ref, (0.1, 0.1))
    c64 = RO.RolloutConfig(n_steps=64)
    RO.rollout(p, ref, GAINS["box"], x0, cfg=c64, u_max=10.0)
    RO.rollout_batch(p, ref, GAINS["box"], jnp.stack([x0, x0]), cfg=c64, save="summary")
    n1, n2 = RO._rollout_jit.jitted()._cache_size(), RO._rollout_batch_jit.jitted()._cache_size()
    ref2 = ref._replace(x=ref.x * 1.0, sigma0=ref.sigma0 + 1e-9)
    for K, x, u in ((GAINS["prism"], x0 * 1.01, 5.0), (np.array(GAINS["h2-box"]), x0, 20)):
        RO.rollout(p.replace(m1=p.m1 * 1.01), ref2, K, x, cfg=c64, u_max=u)
        RO.rollout_batch(p, ref2, K, jnp.stack([x, x]) * 0.99, cfg=c64, save="summary")
    assert RO._rollout_jit.jitted()._cache_size() == n1
    assert RO._rollout_batch_jit.jitted()._cache_size() == n2


def test_batch_matches_single_and_mismatch(ref):
    p = DEFAULT_PARAMS
    d = np.array([[0.2, 0.2], [0.1, -0.1], [0.05, 0.15]])
    x0s = RO.initial_state(ref, d)
    K = GAINS["h2-prism"]
    batch = RO.rollout_batch(p, ref, K, x0s, cfg=C256, u_max=10.0)
    summ = RO.rollout_batch(p, ref, K, x0s, cfg=C256, u_max=10.0, save="summary")
    one = RO.rollout(p, ref, K, x0s[1], cfg=C256, u_max=10.0)
    np.testing.assert_allclose(batch.x[1], one.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(summ.x_final, batch.x[:, -1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        summ.peak_tau, jnp.max(jnp.abs(batch.tau), axis=1), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(summ.e_final, batch.e[:, -1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(summ.e0, batch.e[:, 0], rtol=0, atol=1e-12)
    # ctrl = plant through the mismatch path equals the shared path
    mm = RO.rollout_batch(p, ref, K, x0s, ctrl=p, cfg=C256, u_max=10.0)
    np.testing.assert_allclose(mm.x, batch.x, rtol=0, atol=1e-10)
    # a batch of plants (model-mismatch sweep) against one plant at a time
    m1 = jnp.array([0.97, 1.0, 1.03]) * p.m1
    plants = jax.tree_util.tree_map(lambda v: jnp.full(3, v), p).replace(m1=m1)
    sweep = RO.rollout_batch(
        plants, ref, K, x0s, ctrl=p, cfg=C256, u_max=10.0, save="summary", batch_plant=True
    )
    for i in range(3):
        one = RO.rollout_batch(
            p.replace(m1=float(m1[i])), ref, K, x0s, ctrl=p, cfg=C256, u_max=10.0
        )
        np.testing.assert_allclose(sweep.x_final[i], one.x[i, -1], rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(sweep.x_final[0] - sweep.x_final[1]))) > 1e-3


@pytest.mark.parametrize("cfg", [C256, RO.RolloutConfig(n_steps=32, method="dop853")])
def test_gradients_match_finite_differences(ref, cfg):
    p = DEFAULT_PARAMS
    x0 = RO.initial_state(ref, (0.2, 0.2))
    K0 = jnp.asarray(GAINS["h2-sampling"])

    def loss(k_rel, x):
        tr = RO.rollout(p, ref, K0 * (1 + k_rel), x, cfg=cfg, u_max=30.0)
        return jnp.sum(tr.e[-1] ** 2) + 1e-3 * jnp.sum(tr.tau**2) / tr.tau.shape[0]

    gk, gx = jax.grad(loss, argnums=(0, 1))(jnp.zeros(4), x0)
    assert bool(jnp.all(jnp.isfinite(gk))) and bool(jnp.all(jnp.isfinite(gx)))
    eps = 1e-6
    for j in range(4):
        dk = jnp.zeros(4).at[j].set(eps)
        fd = (loss(dk, x0) - loss(-dk, x0)) / (2 * eps)
        np.testing.assert_allclose(gk[j], fd, rtol=1e-4, atol=1e-8)
        dx = jnp.zeros(4).at[j].set(eps)
        fd = (loss(jnp.zeros(4), x0 + dx) - loss(jnp.zeros(4), x0 - dx)) / (2 * eps)
        np.testing.assert_allclose(gx[j], fd, rtol=1e-4, atol=1e-6)


def test_initial_state_and_validation(ref):
    x0 = RO.initial_state(ref, (0.2, -0.1))
    np.testing.assert_allclose(x0[:2], ref.x[0, :2], rtol=0, atol=0)
    np.testing.assert_allclose(x0[2:], ref.x[0, 2:] * jnp.array([1.2, 0.9]), rtol=1e-15, atol=0)
    assert RO.initial_state(ref, np.zeros((5, 2))).shape == (5, 4)
    with pytest.raises(ValueError, match="u_max"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, u_max=-1.0)
    with pytest.raises(ValueError, match="n_steps"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, cfg=RO.RolloutConfig(n_steps=0))


class _FeedForward(NamedTuple):
    """A reference signal with a feed-forward w_ref(t) = a sin(2π t / T) on the default step."""

    ref: R.Reference
    a: jax.Array

    @property
    def T(self):
        return self.ref.T

    def w(self, t):
        return self.a * jnp.sin(2 * jnp.pi * t / self.ref.T)

    def drive(self, t):
        return RO.Drive(R.reference_xi(self.ref, t), self.w(t))

    def state(self, t):
        return R.reference_state(self.ref, t)


@pytest.mark.parametrize("u_max", [None, 10.0])
def test_feed_forward_reference_against_solve_ivp(ref, u_max):
    """w = w_ref(t) + K e through a user's ReferenceSignal, against the core-function loop."""
    sig = _FeedForward(ref, jnp.asarray(3.0))
    K = GAINS["h2-prism"]
    x0 = RO.initial_state(ref, (0.1, -0.1))
    cfg = RO.RolloutConfig(n_steps=2048, locate_switches=True)
    tr = RO.rollout(DEFAULT_PARAMS, sig, K, x0, cfg=cfg, u_max=u_max)
    assert not bool(tr.flags.failed)
    want = _solve_ivp(ref, K, x0, u_max, sig.w)
    err = np.max(np.abs(np.asarray(tr.x[-1]) - want))
    assert err < (1e-8 if u_max is None else 1e-6), err
    # the feed-forward does act: without it the final state differs
    plain = RO.rollout(DEFAULT_PARAMS, ref, K, x0, cfg=cfg, u_max=u_max)
    assert float(jnp.max(jnp.abs(plain.x[-1] - tr.x[-1]))) > 1e-3


def test_vmap_of_rollout_is_rollout_batch(ref):
    """One code path: jax.vmap of the single rollout gives the batched wrapper's results."""
    x0s = RO.initial_state(ref, np.array([[0.2, 0.2], [-0.1, 0.15]]))
    K = GAINS["h2-box"]
    for save in RO.SAVE:
        a = jax.vmap(
            lambda x: RO.rollout(DEFAULT_PARAMS, ref, K, x, cfg=C256, u_max=10.0, save=save)
        )(x0s)
        b = RO.rollout_batch(DEFAULT_PARAMS, ref, K, x0s, cfg=C256, u_max=10.0, save=save)
        for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(u, v, rtol=1e-13, atol=1e-13)
    assert isinstance(b, RO.Summary) and b.x_final.shape == (2, 4)


def test_success_criterion(ref):
    """``tracks``: no flag and ‖x(T) − x_ref(T)‖∞ ≤ ρ‖x(0) − x_ref(0)‖∞ (+ tol), on a summary."""
    failed = np.array([False, False, True, False])
    fin = np.array([0.1, 0.2, 0.0, 0.2 + 5e-7])
    ini = np.array([0.2, 0.2, 0.2, 0.2])
    np.testing.assert_array_equal(RO.tracks(failed, fin, ini), [True, True, False, False])
    np.testing.assert_array_equal(RO.tracks(failed, fin, ini, tol=1e-6), [True, True, False, True])
    np.testing.assert_array_equal(RO.tracks(failed, fin, ini, rho=0.5), [True, False, False, False])
    x0s = RO.initial_state(ref, np.array([[0.2, 0.2], [-0.2, 0.15]]))
    s = RO.rollout_batch(DEFAULT_PARAMS, ref, GAINS["box"], x0s, cfg=C512, save="summary")
    x_ref = np.asarray(jax.vmap(lambda t: R.reference_state(ref, t))(jnp.array([0.0, ref.T])))
    ini = np.max(np.abs(np.asarray(x0s) - x_ref[0]), axis=1)
    fin = np.max(np.abs(np.asarray(s.x_final) - x_ref[1]), axis=1)
    np.testing.assert_allclose(s.x_err_initial, ini, rtol=1e-15, atol=0)
    np.testing.assert_allclose(s.x_err_final, fin, rtol=1e-15, atol=0)
    want = ~np.asarray(s.flags.failed) & (fin <= ini)
    np.testing.assert_array_equal(s.tracks(), want)
    # the paper's case tracks (ratio 0.18); the slow stance leg ends just above its start (1.002)
    assert want[0] and not want[1] and not np.asarray(s.flags.failed).any()


def test_config_is_static_and_checked(ref):
    assert RO.RolloutConfig() == RO.DEFAULT and hash(RO.RolloutConfig()) == hash(RO.DEFAULT)
    assert RO.SIMULATION == RO.DEFAULT.replace(n_steps=4096, locate_switches=True)
    assert RO.MONTE_CARLO.n_steps == 2048 and RO.MONTE_CARLO.locate_switches
    for bad in (dict(n_steps=0), dict(n_steps=2.5), dict(s_min=0.0), dict(locate_switches=1)):
        with pytest.raises(InputError):
            RO.RolloutConfig(**bad)
    x0 = RO.initial_state(ref)
    with pytest.raises(InputError, match="save"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, save="everything")
    with pytest.raises(InputError, match="cfg"):
        RO.rollout(DEFAULT_PARAMS, ref, GAINS["box"], x0, cfg=2048)


class _Ev(NamedTuple):
    dx: jax.Array


def test_fsal_and_split_steps_match_plain_rk4():
    """rk4_fsal (evaluation reuse, time input as a value) and rk4_split (two sub-steps) against
    the plain rk4_step on a time-dependent linear field; rk4_split at an RK4-exact cubic."""
    A = jnp.array([[0.0, 1.0], [-4.0, -0.3]])

    def f(x, t):
        return A @ x + jnp.array([0.0, jnp.cos(3 * t)])

    field = lambda x, t: _Ev(f(x, t))  # noqa: E731
    x, t0, dt = jnp.array([0.3, -1.0]), 0.2, 0.05
    x1, stages = integrators.rk4_fsal(field, x, field(x, t0), dt, t0 + dt / 2, t0 + dt)
    np.testing.assert_allclose(x1, integrators.rk4_step(f, x, t0, dt), rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(stages[-1].dx, f(x1, t0 + dt), rtol=1e-15, atol=1e-16)
    xs, st = integrators.rk4_split(field, lambda t: t, x, field(x, t0), t0, dt, 0.3)
    want = integrators.rk4_step(
        f, integrators.rk4_step(f, x, t0, 0.3 * dt), t0 + 0.3 * dt, 0.7 * dt
    )
    np.testing.assert_allclose(xs, want, rtol=1e-15, atol=1e-16)
    assert len(st) == 8
    # RK4 integrates dx/dt = t³ exactly, so the split step equals the exact value
    cubic = lambda x, t: _Ev(jnp.array([t**3]))  # noqa: E731
    xs, _ = integrators.rk4_split(cubic, lambda t: t, jnp.zeros(1), cubic(0, 0.0), 0.0, 1.0, 0.37)
    np.testing.assert_allclose(xs, [0.25], rtol=1e-15, atol=0)
    assert float(integrators.linear_crossing(1.0, -3.0)) == 0.25


@pytest.mark.parametrize("design", ["box", "h2-sampling"])
def test_dop853_accuracy_against_solve_ivp(ref, design):
    """The 8th-order method (``method="dop853"``) vs DOP853 (rtol 1e-10), δ = 0.2.

    Measured: unsaturated 1.0e-8 (box, ‖K‖ ≈ 1e5) and 1e-10 (h2-sampling) at 64 steps; with
    saturation ±10 Nm and located switches only 2.8e-5 (box) and 2.8e-8 at 256 steps (the
    switching instant is located by linear interpolation over a long step): use RK4 there.
    """
    for u_max, n, tol in ((None, 64, 3e-8), (10.0, 256, 1e-4)):
        assert _final_error(ref, design, u_max, n=n, method="dop853") < tol


def test_dop853_is_eighth_order():
    """Halving the step divides the error of a smooth linear time-varying ODE by about 2⁸."""
    A = jnp.array([[0.0, 1.0], [-4.0, -0.3]])

    def field(x, t):
        return _Ev(A @ x + jnp.array([0.0, jnp.cos(3 * t)]))

    def solve(n):
        x, dt = jnp.array([0.3, -1.0]), 2.0 / n
        ev = field(x, 0.0)
        for k in range(n):
            t = k * dt
            inner = [t + c * dt for c in integrators.DOP853.inner_nodes]
            x, st = integrators.erk_step(integrators.DOP853, field, x, ev, dt, inner, t + dt)
            ev = st[-1]
        return x

    exact = solve(256)
    e1, e2 = (float(jnp.max(jnp.abs(solve(n) - exact))) for n in (8, 16))
    assert 150 < e1 / e2 < 400, (e1, e2)
    for tab in integrators.TABLEAUX.values():  # consistency: Σ b = 1, row sums = c
        assert abs(sum(tab.b) - 1) < 1e-14
        for row, c in zip(tab.a, tab.c[1:]):
            assert abs(sum(row) - c) < 1e-14


def test_chunked_batch_equals_one_vmap(ref):
    """Chunks (lax.map) give the one-vmap results: RK4 bitwise; DOP853 to rounding (its
    materialised stage derivatives compile to slightly different code per batch shape)."""
    x0s = RO.initial_state(ref, np.random.default_rng(3).uniform(-0.2, 0.2, (5, 2)))
    for cfg in (C256, RO.RolloutConfig(n_steps=32, method="dop853")):
        a = RO.rollout_batch(DEFAULT_PARAMS, ref, GAINS["h2-box"], x0s, cfg=cfg, chunk=None)
        b = RO.rollout_batch(DEFAULT_PARAMS, ref, GAINS["h2-box"], x0s, cfg=cfg, chunk=2)
        for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12)
    with pytest.raises(InputError, match="chunk"):
        RO.rollout_batch(DEFAULT_PARAMS, ref, GAINS["box"], x0s, chunk=0)
    with pytest.raises(InputError, match="method"):
        RO.RolloutConfig(method="euler")
