"""The interval type, the interval field of the walker and the validated flow enclosure
(docs/validated.md), against independent references: sampled float points (≥ 10⁵ per
operation), exact rational arithmetic (fractions) for + − × ÷, jaxacro's own JAX field and its
Jacobian (jax.jacfwd), and 10 000 RK4 trajectories of jaxacro's walker field. A planted error
(the Taylor remainder left out) must make the flow check fail."""

from __future__ import annotations

import operator
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import designs, flow, integrators, jet
from jaxacro import interval as iv
from jaxacro.errors import InputError
from jaxacro.model import dynamics
from jaxacro.walking import closedloop as CL
from jaxacro.walking import enclosure, hybrid
from jaxacro.walking.gait import gait_state

N = 100_000
rng = np.random.default_rng(20261224)


def _random_intervals(n, scale=10.0, max_width=5.0, seed=0):
    """n random intervals with mixed signs, widths from 0 (points) to max_width, and one
    uniform point inside each."""
    r = np.random.default_rng(seed)
    c = r.uniform(-scale, scale, n)
    w = max_width * r.uniform(0, 1, n) ** 3
    w[: n // 10] = 0.0  # points
    lo, hi = c - w / 2, c + w / 2
    x = lo + (hi - lo) * r.uniform(0, 1, n)
    return iv.Interval(lo, hi), np.clip(x, lo, hi)


BINARY = {"add": operator.add, "sub": operator.sub, "mul": operator.mul, "div": operator.truediv}


@pytest.mark.parametrize("name", BINARY)
def test_binary_ops_enclose_sampled_points_and_exact_results(name):
    op = BINARY[name]
    X, x = _random_intervals(N, seed=1)
    Y, y = _random_intervals(N, seed=2)
    if name == "div":  # divisors away from 0 (containing 0 is refused, tested below)
        keep = (Y.lo > 0) | (Y.hi < 0)
        X, x, Y, y = X[keep], x[keep], Y[keep], y[keep]
        assert keep.sum() > N // 2
    Z = op(X, Y)
    assert np.all(iv.contains(Z, op(x, y)))
    # the exact rational result of the sampled points (not only their float result)
    for i in range(0, len(x), len(x) // 2000):
        exact = op(Fraction(x[i]), Fraction(y[i]))
        assert Fraction(Z.lo[i]) <= exact <= Fraction(Z.hi[i]), (name, x[i], y[i])


UNARY = {
    "sin": (iv.sin, np.sin),
    "cos": (iv.cos, np.cos),
    "exp": (iv.exp, np.exp),
    "arctan": (iv.arctan, np.arctan),
    "sqrt": (iv.sqrt, np.sqrt),
    "square": (lambda v: v**2, np.square),
    "cube": (lambda v: v**3, lambda v: v**3),
    "pow4": (lambda v: iv.power(v, 4), lambda v: v**4),
}


@pytest.mark.parametrize("name", UNARY)
def test_unary_ops_enclose_sampled_points(name):
    fi, ff = UNARY[name]
    X, _ = _random_intervals(N, scale=3.0 if name == "exp" else 10.0, max_width=8.0, seed=3)
    if name == "sqrt":
        X = iv.Interval(np.abs(X.lo).clip(max=np.abs(X.hi)), np.maximum(np.abs(X.lo), np.abs(X.hi)))
    Z = fi(X)
    for k in range(4):  # four sampled points per interval, ends included
        u = rng.uniform(0, 1, X.shape) if k > 1 else np.full(X.shape, float(k))
        x = np.clip(X.lo + (X.hi - X.lo) * u, X.lo, X.hi)
        assert np.all(iv.contains(Z, ff(x))), name


OUTWARD = {**BINARY, "sqrt": None, "exp": None, "sin": None, "cos": None, "arctan": None}


@pytest.mark.parametrize("name", OUTWARD)
def test_bounds_are_not_tighter_than_the_float_result(name):
    """On point intervals every bound lies strictly outside numpy's float result: the result
    was rounded outward, not to nearest."""
    x = rng.uniform(0.1, 10.0, N)
    y = rng.uniform(0.1, 10.0, N)
    X, Y = iv.point(x), iv.point(y)
    if name in BINARY:
        Z, f = BINARY[name](X, Y), BINARY[name](x, y)
    else:
        Z, f = UNARY[name][0](X), UNARY[name][1](x)
    assert np.all(Z.lo < f) and np.all(f < Z.hi), name


def test_sin_cos_over_wide_intervals_hold_their_extrema_and_stay_tight():
    n = 20_000
    c = rng.uniform(-20, 20, n)
    w = rng.uniform(0, 8, n)
    X = iv.Interval(c - w / 2, c + w / 2)
    grid = np.linspace(0, 1, 801)
    for fi, ff in ((iv.sin, np.sin), (iv.cos, np.cos)):
        Z = fi(X)
        vals = ff(X.lo[:, None] + (X.hi - X.lo)[:, None] * grid[None, :])  # (n, 801)
        assert np.all(Z.lo <= vals.min(1)) and np.all(vals.max(1) <= Z.hi)
        # the true max/min over the interval: the dense sample's up to (w/800)²/2
        slack = 0.5 * (w / 800) ** 2 + 1e-12
        assert np.all(Z.hi - vals.max(1) <= slack) and np.all(vals.min(1) - Z.lo <= slack)
    # an interval holding a maximum of sin reaches 1 exactly, width ≥ 2π gives [−1, 1]
    k = rng.integers(-3, 4, 1000)
    peak = np.pi / 2 + 2 * np.pi * k
    Z = iv.sin(iv.Interval(peak - 1e-3, peak + 1e-3))
    assert np.all(Z.hi == 1.0) and np.all(Z.lo < np.sin(peak + 1e-3))
    Z = iv.cos(iv.Interval(np.pi * (2 * k + 1) - 1e-7, np.pi * (2 * k + 1) + 1e-7))
    assert np.all(Z.lo == -1.0)
    Z = iv.sin(iv.Interval(0.3, 0.3 + 2 * np.pi))
    assert float(Z.lo) == -1.0 and float(Z.hi) == 1.0


def test_division_by_an_interval_holding_zero_and_bad_input_are_refused():
    with pytest.raises(InputError, match="contains 0"):
        iv.Interval(1.0, 2.0) / iv.Interval(-1.0, 1.0)
    with pytest.raises(InputError, match="contains 0"):
        1.0 / iv.Interval(0.0, 1.0)
    with pytest.raises(InputError, match="negative"):
        iv.sqrt(iv.Interval(-1.0, 1.0))
    with pytest.raises(InputError, match="lo ≤ hi"):
        iv.Interval(2.0, 1.0)
    with pytest.raises(InputError, match="NaN"):
        iv.Interval(np.nan, 1.0)
    with pytest.raises(InputError, match="integer exponent"):
        iv.power(iv.Interval(1.0, 2.0), 0.5)


def test_even_powers_and_products_of_intervals_holding_zero():
    X = iv.Interval(-2.0, 3.0)
    sq = X**2
    assert float(sq.lo) == 0.0 and 9.0 < float(sq.hi) < 9.0 + 1e-12
    cube = X**3
    assert float(cube.lo) <= -8.0 and float(cube.hi) >= 27.0
    prod = X * X  # no dependency tracking: the product of two independent copies
    assert float(prod.lo) <= -6.0 and float(prod.hi) >= 9.0


def test_set_operations():
    a, b = iv.Interval([0.0, -1.0], [1.0, 2.0]), iv.Interval([0.5, 3.0], [2.0, 4.0])
    h = iv.hull(a, b)
    np.testing.assert_array_equal(h.lo, [0.0, -1.0])
    np.testing.assert_array_equal(h.hi, [2.0, 4.0])
    m = iv.intersection(a[0], b[0])
    assert (float(m.lo), float(m.hi)) == (0.5, 1.0)
    with pytest.raises(InputError, match="do not intersect"):
        iv.intersection(a, b)
    w = iv.width(a)  # an upper bound, one ulp above when hi − lo is exact
    assert np.all(w >= [1.0, 3.0]) and np.all(w <= np.nextafter([1.0, 3.0], np.inf))
    np.testing.assert_array_equal(iv.midpoint(a), [0.5, 0.5])
    np.testing.assert_array_equal(iv.contains(a, [1.0, 2.5]), [True, False])
    assert iv.subset(iv.Interval(0.2, 0.3), a[0]) and not iv.subset(a[1], a[0])
    c = np.array([1.0, 2.0])
    z = iv.around(c, 0.1)
    assert np.all(z.lo < c - 0.1) and np.all(z.hi > c + 0.1)


def test_dual_encloses_the_gradient_including_the_clip():
    """f(x, y) = clip(x sin y / (1 + x²) + arctan(x y), −0.5, 0.5): value and gradient over
    boxes enclose the value and the analytic gradient at sampled points (0 beyond the clip)."""

    def f(ops, x, y):
        return ops.clip(x * ops.sin(y) / (1.0 + x**2) + ops.arctan(x * y), -0.5, 0.5)

    def grad(x, y):
        u = x * np.sin(y) / (1 + x**2) + np.arctan(x * y)
        gx = np.sin(y) * (1 - x**2) / (1 + x**2) ** 2 + y / (1 + (x * y) ** 2)
        gy = x * np.cos(y) / (1 + x**2) + x / (1 + (x * y) ** 2)
        inside = np.abs(u) < 0.5
        return np.where(inside, gx, 0.0), np.where(inside, gy, 0.0)

    n = 2000
    c = rng.uniform(-2, 2, (n, 2))
    r = rng.uniform(0, 0.3, (n, 2))
    for i in range(0, n, 10):
        box = iv.Interval(c[i] - r[i], c[i] + r[i])
        vx, vy = iv.Dual.variables(box)
        out = f(iv.DUAL_OPS, vx, vy)
        p = c[i] + r[i] * rng.uniform(-1, 1, (50, 2))
        assert np.all(iv.contains(out.value, f(iv.FLOAT_OPS, p[:, 0], p[:, 1])))
        gx, gy = grad(p[:, 0], p[:, 1])
        assert np.all(iv.contains(out.grad[0], gx)) and np.all(iv.contains(out.grad[1], gy))


# ---------------------------------------------------------------------------------------------
# Jets: Taylor coefficients against closed forms


def test_jet_arithmetic_against_closed_form_series():
    p = 7
    s = jet.Jet((0.0, 1.0) + (0.0,) * (p - 1))  # the identity s
    a, b = 0.7, -1.3
    u = a + b * s
    fact = np.cumprod([1.0, *range(1, p + 1)])
    k = np.arange(p + 1)
    sin_ref = np.sin(a + k * np.pi / 2) * b**k / fact  # sin^(k)(a) b^k / k!
    cos_ref = np.cos(a + k * np.pi / 2) * b**k / fact
    np.testing.assert_allclose(jet.JET_OPS.sin(u).c, sin_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(jet.JET_OPS.cos(u).c, cos_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose((1.0 / (1.0 - s)).c, np.ones(p + 1), rtol=0, atol=1e-15)
    at_ref = [0, 1, 0, -1 / 3, 0, 1 / 5, 0, -1 / 7]  # arctan s
    np.testing.assert_allclose(jet.JET_OPS.arctan(s).c, at_ref, rtol=0, atol=1e-15)
    sq = (u**2).c
    np.testing.assert_allclose(sq[:3], [a * a, 2 * a * b, b * b], rtol=1e-15)
    # the solution of x' = 1 + x², x(0) = 0 is tan t: 1, 1/3, 2/15, 17/315 at t, t³, t⁵, t⁷
    coeffs = jet.solution(lambda ops, x, t: (1.0 + x[0] * x[0],), (0.0,), 0.0, p)
    tan_ref = [0, 1, 0, 1 / 3, 0, 2 / 15, 0, 17 / 315]
    np.testing.assert_allclose([c[0] for c in coeffs], tan_ref, rtol=1e-14, atol=1e-16)
    with pytest.raises(jet.NonSmooth):
        jet.JET_OPS.clip(iv.Interval(0.0, 2.0) + s, -1.0, 1.0)


def test_interval_jets_enclose_float_jets():
    """The Taylor coefficients of x' = f on an interval start hold the float coefficients of
    sampled starts (f with sin, cos, arctan, a quotient and a time term)."""

    def fn(ops, x, t):
        return (
            x[1] + 0.1 * t,
            ops.sin(x[0]) * ops.cos(x[1]) - ops.arctan(x[1]) / (2.0 + x[0] * x[0]),
        )

    box = iv.Interval([0.2, -0.4], [0.3, -0.35])
    T = iv.Interval(0.1, 0.15)
    ci = jet.solution(fn, (box[0], box[1]), T, 5)
    for _ in range(500):
        x0 = box.lo + (box.hi - box.lo) * rng.uniform(0, 1, 2)
        t0 = rng.uniform(0.1, 0.15)
        cf = jet.solution(fn, tuple(x0), t0, 5)
        for k in range(6):
            assert np.all(iv.contains(iv.stack(ci[k]), np.array(cf[k], dtype=float))), k


# ---------------------------------------------------------------------------------------------
# The walker's closed-loop field


U_MAX = 10.0


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    g = gait_256
    K = np.asarray(designs.build("h2-box", gait_mu).K)
    jf = jax.jit(
        lambda x, t: dynamics(g.walker, x, hybrid.controller_torque(g, jnp.asarray(K), x, t, U_MAX))
    )
    return g, K, jf


def _states_near_the_gait(g, n, seed):
    r = np.random.default_rng(seed)
    ts = r.uniform(0, float(g.T), n)
    xs = np.stack([np.asarray(gait_state(g, t)) for t in ts])
    xs = xs + r.normal(size=(n, 4)) * np.array([0.02, 0.02, 0.3, 0.3])
    return ts, xs


def test_generic_float_field_is_jaxacros_walker_field(setup):
    """The one text of walking.closedloop on floats = dynamics(w, x, controller_torque(...)) of
    walking.hybrid (the RK4 walk's field) to 1e-12, saturated points included."""
    g, K, jf = setup
    d = CL.field_data(g, K, U_MAX, intervals=False)
    ts, xs = _states_near_the_gait(g, 300, seed=4)
    n_sat = 0
    for t, x in zip(ts, xs, strict=True):
        ref = np.asarray(jf(jnp.asarray(x), t))
        dx, tau_u, _ = CL.field(iv.FLOAT_OPS, d, tuple(x), t, CL.cell_of(d, t))
        np.testing.assert_allclose(dx, ref, rtol=1e-12, atol=1e-12 * (1 + np.abs(ref).max()))
        n_sat += abs(tau_u) > U_MAX
    assert 5 < n_sat < 295  # both branches of the clip are exercised


def test_interval_field_encloses_the_float_field_over_boxes(setup):
    """Over small random boxes of (x, t) in one cell, the interval field holds jaxacro's field at
    sampled points of the box, and the dual's Jacobian holds jax.jacfwd of it."""
    g, K, jf = setup
    d = CL.field_data(g, K, U_MAX, intervals=True)
    jac = jax.jit(jax.jacfwd(jf, argnums=(0, 1)))
    ts, xs = _states_near_the_gait(g, 40, seed=5)
    hg = d.h_g
    for t, x in zip(ts, xs, strict=True):
        cell = min(int(t / hg), CL.n_cells(d) - 1)
        rad = np.array([1e-3, 1e-3, 1e-2, 1e-2])
        X = iv.Interval(x - rad, x + rad)
        T = iv.Interval(cell * hg, (cell + 1) * hg)
        F = iv.stack(CL.field(iv.INTERVAL_OPS, d, tuple(X[i] for i in range(4)), T, cell)[0])
        v = iv.Dual.variables(iv.stack([*(X[i] for i in range(4)), T]))
        out = CL.field(iv.DUAL_OPS, d, tuple(v[:4]), v[4], cell)[0]
        J = iv.stack([o.grad for o in out])
        for _ in range(25):
            p = x + rad * rng.uniform(-1, 1, 4)
            tp = (cell + rng.uniform(0, 1)) * hg
            assert np.all(iv.contains(F, np.asarray(jf(jnp.asarray(p), tp))))
            jx, jt = jac(jnp.asarray(p), tp)
            assert np.all(
                iv.contains(J, np.concatenate([np.asarray(jx), np.asarray(jt)[:, None]], 1))
            )


# ---------------------------------------------------------------------------------------------
# The validated flow


N_TRAJ = 10_000
N_CELLS = 4  # T/64 of the 256-cell gait: a fraction of a step
SUBSTEPS = 4
RADIUS = 1e-4  # the δ-box, dq(0) = dq_ref(0)(1 + δ)


def _float_trajectories(g, K, deltas, n_cells, per_cell):
    """RK4 (jaxacro.integrators.rk4_step on the walker's field) from the δ starts, the states
    at the cell ends, shape (n_cells + 1, n, 4)."""
    hg = float(g.t[1] - g.t[0])
    h = hg / per_cell
    x0 = np.asarray(g.x0)
    starts = np.concatenate([np.tile(x0[:2], (len(deltas), 1)), x0[2:] * (1 + deltas)], 1)

    def field(x, t):
        return dynamics(g.walker, x, hybrid.controller_torque(g, jnp.asarray(K), x, t, U_MAX))

    @jax.jit
    def run(x):
        def body(x, k):
            x1 = integrators.rk4_step(field, x, k * h, h, field(x, k * h))
            return x1, x1

        _, xs = jax.lax.scan(body, x, jnp.arange(n_cells * per_cell, dtype=jnp.float64))
        return jnp.concatenate([x[None], xs[per_cell - 1 :: per_cell]])

    return np.asarray(jax.vmap(run, out_axes=1)(jnp.asarray(starts)))


def _sampled(g, K, radius, seed):
    """N_TRAJ starts in the δ-box (its 4 corners among them): RK4 states at the cell ends (on
    T/16384 steps) and their largest difference from RK4 on twice the step (an error scale)."""
    deltas = np.random.default_rng(seed).uniform(-radius, radius, (N_TRAJ, 2))
    deltas[:4] = radius * np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])
    fine = _float_trajectories(g, K, deltas, N_CELLS, 64)
    coarse = _float_trajectories(g, K, deltas, N_CELLS, 32)
    return fine, float(np.max(np.abs(fine - coarse)))


@pytest.fixture(scope="module")
def trajectories(setup):
    g, K, _ = setup
    return _sampled(g, K, RADIUS, seed=6)


@pytest.mark.parametrize("order", [1, 4])
def test_flow_enclosure_holds_10000_float_trajectories(setup, trajectories, order):
    g, K, _ = setup
    fine, rk4_err = trajectories
    res = _enclose(g, K, RADIUS, order)
    assert res.failed_at is None and res.boxes.shape == (N_CELLS + 1, 4)
    w = res.widths
    spread = fine.max(1) - fine.min(1)  # the sampled image's extent per cell end, (m, 4)
    assert rk4_err < 1e-3 * spread[1:].min()  # the float references are accurate enough
    for k in range(N_CELLS + 1):
        assert np.all(iv.contains(res.boxes[k], fine[k])), k
    # and the enclosure is not vacuous: within a small factor of the sampled spread
    assert np.all(w[1:] < 50 * spread[1:]), (w, spread)


def _enclose(g, K, radius, order, substeps=SUBSTEPS):
    return enclosure.enclose(
        g,
        K,
        U_MAX,
        enclosure.delta_box(g, radius),
        n_cells=N_CELLS,
        substeps=substeps,
        order=order,
    )


def _missed(res, fine) -> float:
    """The fraction of the sampled endpoints outside the enclosure at the last cell end."""
    return float(np.mean(~np.all(iv.contains(res.boxes[-1], fine[-1]), axis=-1)))


def test_a_planted_error_in_the_first_order_remainder_makes_the_flow_check_fail(
    setup, trajectories, monkeypatch
):
    """The first-order step's remainder h²/2 (J f + f_t)(B) left out (an unsound step): the
    enclosure misses most endpoints, so the containment check above can fail."""
    g, K, _ = setup
    fine, _ = trajectories
    monkeypatch.setattr(flow, "_remainder", lambda fn, b, t_span, h: iv.point(np.zeros(4)))
    assert _missed(_enclose(g, K, RADIUS, 1), fine) > 0.5


def test_a_planted_error_in_the_taylor_remainder_makes_the_flow_check_fail(setup, monkeypatch):
    """Order 4, one step per gait cell, from a δ-box of radius 1e-9, where the Lagrange
    remainder h⁵ x_5(B) is what the width is made of: the sound enclosure holds the 10 000
    endpoints, the one without the remainder misses most of them. (From the 1e-4 box on
    quarter cells the remainder is far below the set's width: leaving it out is not visible.)"""
    g, K, _ = setup
    fine, rk4_err = _sampled(g, K, 1e-9, seed=7)
    res = _enclose(g, K, 1e-9, 4, substeps=1)
    assert rk4_err < 1e-2 * float(np.min(res.widths[-1]))
    assert _missed(res, fine) == 0.0
    monkeypatch.setattr(flow, "_lagrange_remainder", lambda fn, b, ts, h, p: iv.point(np.zeros(4)))
    assert _missed(_enclose(g, K, 1e-9, 4, substeps=1), fine) > 0.5


def test_enclose_refuses_bad_arguments(setup):
    g, K, _ = setup
    with pytest.raises(InputError, match="power of 2"):
        enclosure.enclose(g, K, U_MAX, enclosure.delta_box(g, 1e-6), n_cells=1, substeps=3)
    with pytest.raises(InputError, match="shape"):
        enclosure.enclose(g, K, U_MAX, iv.point(np.zeros(3)), n_cells=1)
