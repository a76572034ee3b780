"""jaxacro.integrators against analytic solutions: RK4's fourth order (slope of the error against
the step, solution by expm) and the cubic Hermite interpolant (exact for cubics, O(h⁴))."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from jaxacro import integrators

A = np.array([[0.0, 1.0], [-4.0, -0.3]])  # a damped oscillator
X0 = np.array([1.0, 0.5])


def _rk4_error(n):
    step = jax.jit(
        integrators.rk4(lambda x, t: jnp.asarray(A) @ x + jnp.array([0.0, jnp.sin(t)]), 2.0 / n)
    )
    x, t = jnp.asarray(X0), 0.0
    for _ in range(n):
        x, t = step(x, t), t + 2.0 / n
    # exact: x(2) of dx/dt = Ax + (0, sin t), by the augmented-state exponential
    # (sin t, cos t) is the solution of dz/dt = [[0, 1], [-1, 0]] z, z(0) = (0, 1)
    big = np.zeros((4, 4))
    big[:2, :2], big[1, 2] = A, 1.0
    big[2:, 2:] = [[0.0, 1.0], [-1.0, 0.0]]
    exact = (sla.expm(2.0 * big) @ np.concatenate([X0, [0.0, 1.0]]))[:2]
    return float(np.max(np.abs(np.asarray(x) - exact)))


def test_rk4_is_fourth_order_with_a_time_dependent_field():
    errs = np.array([_rk4_error(n) for n in (40, 80, 160)])
    slopes = np.log2(errs[:-1] / errs[1:])
    np.testing.assert_allclose(slopes, 4.0, rtol=0.05, atol=0)  # measured 4.11, 4.06


def test_rk4_step_on_a_pytree_and_reused_k1():
    def field(x, t):
        return {"a": x["b"], "b": -x["a"] + t}

    x = {"a": jnp.asarray(0.3), "b": jnp.asarray(-0.2)}
    full = integrators.rk4_step(field, x, 0.1, 0.05)
    reuse = integrators.rk4_step(field, x, 0.1, 0.05, k1=field(x, 0.1))
    for k in x:
        np.testing.assert_array_equal(np.asarray(full[k]), np.asarray(reuse[k]))
    # one step of the linear field equals its 4th-order Taylor polynomial exactly (t-term: the
    # forcing t is linear, RK4 integrates it exactly as well)
    M = np.array([[0.0, 1.0], [-1.0, 0.0]])
    h = 0.05
    taylor = sum(np.linalg.matrix_power(h * M, k) / math.factorial(k) for k in range(5))
    hom = integrators.rk4_step(lambda x, t: {"a": x["b"], "b": -x["a"]}, x, 0.0, h)
    want = taylor @ np.array([0.3, -0.2])
    np.testing.assert_allclose([float(hom["a"]), float(hom["b"])], want, rtol=1e-14, atol=0)


def test_hermite_exact_for_cubics_and_fourth_order():
    def y(t):
        return 2.0 - t + 0.5 * t**2 - 3.0 * t**3

    def dy(t):
        return -1.0 + t - 9.0 * t**2

    t0, dt = 0.4, 0.3
    th = np.linspace(0.0, 1.0, 11)
    got = integrators.hermite(y(t0), dy(t0), y(t0 + dt), dy(t0 + dt), dt, th)
    np.testing.assert_allclose(got, y(t0 + th * dt), rtol=1e-14, atol=0)
    # sin at the midpoint: error ∝ dt⁴ (halving dt divides it by 16)
    errs = []
    for dt in (0.2, 0.1, 0.05):
        mid = integrators.hermite(np.sin(1.0), np.cos(1.0), np.sin(1 + dt), np.cos(1 + dt), dt, 0.5)
        errs.append(abs(float(mid) - np.sin(1 + 0.5 * dt)))
    np.testing.assert_allclose(np.array(errs[:-1]) / np.array(errs[1:]), 16.0, rtol=0.03, atol=0)
