"""The graded rollout grid and the 5th-order tableaux (docs/performance.md)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxacro  # noqa: F401  (float64)
from experiments import benchmark as bm
from jaxacro import model
from jaxacro import rollout as ro
from jaxacro.errors import InputError
from jaxacro.integrators import DOPRI5, TSIT5, erk_step


@pytest.fixture(scope="module")
def ref(paper_ref):
    return paper_ref  # R.pseudo_passive_step(model.DEFAULT_PARAMS) (tests/conftest.py)


def test_node_times_uniform_and_graded():
    T = 0.3
    u = ro.node_times(T, ro.RolloutConfig(n_steps=8))
    np.testing.assert_allclose(u, np.linspace(0, T, 9), rtol=0, atol=1e-15)
    t = np.asarray(ro.node_times(T, ro.RolloutConfig(n_steps=16, grading=5.0)))
    h = np.diff(t)
    assert t[0] == 0.0 and t[-1] == T and np.all(h > 0)
    np.testing.assert_allclose(h[0] / h[-1], 5.0, rtol=1e-9)
    np.testing.assert_allclose(h[1:] / h[:-1], (1 / 5.0) ** (1 / 15), rtol=1e-9)  # geometric
    with pytest.raises(InputError, match="grading"):
        ro.RolloutConfig(grading=0.5)


def test_graded_dop853_matches_scipy(ref):
    """On the benchmark's closed loop (H2 gain, δ = ±20%), against solve_ivp DOP853 at
    rtol 1e-11: the graded and the uniform grid at 36 steps both reach 1e-5 (which of them is
    more accurate depends on the trajectory; the benchmark's accuracy set decides)."""
    P = model.DEFAULT_PARAMS
    K = np.asarray(bm.design_gain("h2-sampling", ref))
    x0 = np.asarray(ro.initial_state(ref, bm.sample_regular_errors(P, ref, K, 2, seed=0)))
    loop = bm.NumpyClosedLoop(P, ref, K)
    tight = np.array([bm.scipy_final_state(loop, x, "DOP853", 1e-11, 1e-11)[0] for x in x0])
    err = {}
    for g in (1.0, 5.0):
        cfg = ro.RolloutConfig(n_steps=36, method="dop853", grading=g)
        s = ro.rollout_batch(P, ref, jnp.asarray(K), x0, cfg=cfg, save="summary")
        assert not np.any(np.asarray(s.flags.failed))
        err[g] = float(np.max(np.abs(np.asarray(s.x_final) - tight)))
    assert err[5.0] < 1e-5 and err[1.0] < 1e-5, err


@pytest.mark.parametrize("tab", [DOPRI5, TSIT5], ids=lambda t: t.name)
def test_fifth_order_tableaux_converge_at_order_five(tab):
    """x' = cos(t) x on [0, 1] (exact x = exp(sin t)): halving h divides the error by ~2⁵."""

    class Ev:
        def __init__(self, dx):
            self.dx = dx

    def field(x, t):
        return Ev(jnp.cos(t) * x)

    def solve(n):
        h, x = 1.0 / n, jnp.float64(1.0)
        for k in range(n):
            t0 = k * h
            inner = [t0 + c * h for c in tab.inner_nodes]
            x, _ = erk_step(tab, field, x, field(x, t0), h, inner, t0 + h)
        return abs(float(x) - np.exp(np.sin(1.0)))

    e1, e2 = solve(8), solve(16)
    assert 2**4.5 < e1 / e2 < 2**5.8


def test_dop853_graded_gradient_matches_finite_differences(ref):
    """d x(T) / dK through the graded DOP853 rollout (reverse mode, with the materialised stage
    derivatives) against central differences of the same rollout."""
    P = model.DEFAULT_PARAMS
    K = jnp.asarray(bm.design_gain("h2-sampling", ref))
    x0 = ro.initial_state(ref, jnp.array([0.05, -0.05]))
    cfg = ro.RolloutConfig(n_steps=16, method="dop853", grading=5.0)

    def f(k):
        return ro.rollout(P, ref, k, x0, cfg=cfg, save="summary").x_final[0]

    g = np.asarray(jax.grad(f)(K))
    for i in range(4):
        step = 1e-6 * abs(float(K[i]))
        e = jnp.zeros(4).at[i].set(step)
        fd = (float(f(K + e)) - float(f(K - e))) / (2 * step)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-12)
