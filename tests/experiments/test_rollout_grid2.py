"""The equidistributing rollout grid: ``RolloutConfig(density=…)`` (docs/performance.md §1)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxacro  # noqa: F401  (float64)
from experiments import benchmark as bm
from jaxacro import model
from jaxacro import reference as R
from jaxacro import rollout as ro
from jaxacro.errors import InputError


def test_equidistribute_splits_the_integral_equally():
    """Against a quadrature of g on a fine midpoint grid: every interval holds 1/n of ∫ g."""
    g = (1.0, 3.0, 0.5, 8.0, 2.0)
    s = ro.equidistribute(g, 7)
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) > 0)
    m = 200_000
    mid = (np.arange(m) + 0.5) / m
    gv = np.asarray(g)[np.minimum((mid * len(g)).astype(int), len(g) - 1)]
    cum = np.concatenate([[0.0], np.cumsum(gv) / m])
    parts = np.diff(np.interp(s, np.linspace(0, 1, m + 1), cum))
    np.testing.assert_allclose(parts, np.sum(g) / len(g) / 7, rtol=1e-4, atol=0)
    np.testing.assert_allclose(ro.equidistribute((2.0,) * 4, 8), np.linspace(0, 1, 9), atol=1e-15)


def test_density_config_validation_and_nodes():
    cfg = ro.RolloutConfig(n_steps=5, method="dop853", density=[1, 2, 4])
    assert cfg.density == (1.0, 2.0, 4.0) and hash(cfg) == hash(cfg.replace())
    t = np.asarray(ro.node_times(0.3, cfg))
    np.testing.assert_allclose(t, 0.3 * ro.equidistribute((1, 2, 4), 5), rtol=1e-15, atol=0)
    assert t[-1] == 0.3
    for bad in ((), (1.0, -1.0), (1.0, np.nan), "abc", ((1.0, 2.0),)):
        with pytest.raises(InputError, match="density"):
            ro.RolloutConfig(density=bad)
    with pytest.raises(InputError, match="grading or density"):
        ro.RolloutConfig(grading=5.0, density=(1.0,))
    with pytest.raises(InputError, match="x0s"):
        ro.equidistributing_density(model.DEFAULT_PARAMS, None, np.zeros(4), np.zeros(4))
    with pytest.raises(InputError, match="n_steps"):
        ro.equidistributing_density(
            model.DEFAULT_PARAMS, None, np.zeros(4), np.zeros((1, 4)), n_steps=0
        )


def _hardest(P, ref, K, seed):
    """Of 64 draws of the benchmark's error range (δ ±20%), the regular one with the smallest
    min |s(q)| (the closed loop gets fast near s = 0), shape (1, 4)."""
    x0 = ro.initial_state(ref, np.random.default_rng(seed).uniform(-0.2, 0.2, (64, 2)))
    s = ro.rollout_batch(P, ref, K, x0, cfg=ro.RolloutConfig(n_steps=512), save="summary")
    min_s = np.where(np.asarray(s.flags.failed), np.inf, np.asarray(s.min_abs_s))
    return np.asarray(x0)[np.argsort(min_s)[:1]]


def test_equidistributed_grid_beats_uniform_against_scipy():
    """The DOP853 density measured along the hardest of 64 draws (one seed; min |s| = 0.97)
    makes DOP853 on the hardest of 64 other draws (another seed; min |s| = 0.87) far more
    accurate than the uniform grid of the same cost (7.8e-7 against 5.3e-5 at 20 steps),
    against solve_ivp DOP853 at rtol 1e-11."""
    P = model.DEFAULT_PARAMS
    ref = R.pseudo_passive_step(P)
    K = jnp.asarray(bm.design_gain("h2-sampling", ref))
    g = ro.equidistributing_density(
        P, ref, K, _hardest(P, ref, K, 1000), n_steps=16, cells=64, sweeps=2, sub=4
    )
    assert len(g) == 64 and all(v > 0 for v in g)
    x0 = _hardest(P, ref, K, 2)
    loop = bm.NumpyClosedLoop(P, ref, np.asarray(K))
    tight = bm.scipy_final_state(loop, x0[0], "DOP853", 1e-11, 1e-11)[0]
    err = {}
    for name, d in (("uniform", None), ("equi", g)):
        cfg = ro.RolloutConfig(n_steps=20, method="dop853", density=d)
        s = ro.rollout_batch(P, ref, K, x0, cfg=cfg, save="summary")
        assert not np.any(np.asarray(s.flags.failed))
        err[name] = float(np.max(np.abs(np.asarray(s.x_final[0]) - tight)))
    assert err["equi"] < err["uniform"] / 10, err
