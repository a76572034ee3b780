"""The scipy baseline of experiments.benchmark integrates the same closed loop as the rollout."""

import jax
import numpy as np
import pytest

from experiments import benchmark as bm
from jaxacro import reference as R
from jaxacro import rollout as ro
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

K_TEST = np.asarray(GAINS["h2-sampling"])


@pytest.fixture(scope="module")
def ref():
    return R.pseudo_passive_step(n_steps=1024)


@pytest.mark.parametrize("u_max", [None, 10.0])
def test_numpy_field_matches_rollout_field(ref, u_max):
    loop = bm.NumpyClosedLoop(DEFAULT_PARAMS, ref, K_TEST, u_max=u_max)
    rng = np.random.default_rng(0)
    for _ in range(20):
        t = rng.uniform(0, ref.T)
        x = np.asarray(ref.x[0]) * (1 + rng.uniform(-0.2, 0.2, 4))
        xr = np.asarray(R.reference_xi(ref, t))
        np.testing.assert_allclose(loop.xi_ref(t), xr, rtol=1e-13, atol=1e-13)
        want = np.asarray(ro.closed_loop_field(DEFAULT_PARAMS, x, xr, K_TEST, u_max=u_max))
        np.testing.assert_allclose(loop(t, x), want, rtol=1e-10, atol=1e-9)


def test_scipy_baseline_and_rollout_agree_on_a_trajectory(ref):
    loop = bm.NumpyClosedLoop(DEFAULT_PARAMS, ref, K_TEST)
    x0 = np.asarray(ro.initial_state(ref, (0.1, -0.1)))
    x_tight, _ = bm.scipy_final_state(loop, x0, "DOP853", 1e-12, 1e-12)
    x_rk45, nfev = bm.scipy_final_state(loop, x0)
    x_jax = np.asarray(
        ro.rollout(
            DEFAULT_PARAMS, ref, K_TEST, x0, cfg=ro.RolloutConfig(n_steps=1024), save="summary"
        ).x_final
    )
    assert np.max(np.abs(x_jax - x_tight)) < 1e-8
    assert np.max(np.abs(x_rk45 - x_tight)) < 1e-5 and nfev > 50


def test_best_time_and_markdown(tmp_path):
    t = bm.best_time(lambda: jax.numpy.ones(3), repeats=2)
    assert t > 0
    res = {
        "design": "h2-sampling",
        "machine": {"cpus": 1, "platform": "x"},
        "baseline": {
            "rtol": 1e-8,
            "atol": 1e-10,
            "seconds_per_trajectory": 0.005,
            "mean_nfev": 300.0,
            "final_error": 1e-7,
            "trajectories": 2,
        },
        "jax": {
            "steps": 192,
            "final_error": 5e-8,
            "step_ladder": [{"steps": 192, "final_error": 5e-8}],
            "methods": {"rk4": {"steps": 192, "final_error": 5e-8, "step_ladder": []}},
        },
        "speedup_vs_scipy": 300.0,
        "speedup_vs_scipy_all_devices": 310.0,
        "best": {"name": "jax_rk4_batched", "batch": 1024},
        "gradient": {"batch": 1024, "ratio": 3.0, "grad_s": 0.3, "forward_s": 0.1},
        "rows": [
            {"name": "scipy", "batch": 1, "steps": 50, "rollouts_per_s": 200.0, "final_error": 1e-7}
        ],
        "breakdown": [{"kernel": "k", "ns_per_stage_per_traj": 10.0, "fraction_of_rollout": 1.0}],
    }
    bm.write_markdown(res, tmp_path / "b.md")
    assert "300×" in (tmp_path / "b.md").read_text()


def test_walking_peers_record_keys():
    """walking_peers (tiny sizes, scipy only): the keys of benchmark.json's walking object, all
    finite, and jaxacro's accuracy against the rtol-1e-12 reference at its RK4 T/128 level."""
    import math

    from experiments.common import walk_bench as WB
    from jaxacro import lmi, polytopes
    from jaxacro.walking import gait as G

    g = G.solve_gait(n_steps=256)
    _, mu = G.mu_samples(g, 100)
    K = np.asarray(lmi.h2(polytopes.box(mu).vertices).require().K)
    sizes = dict(batch=8, batch_diffrax=4, batch_grad=8, n_scipy=1, repeats=1, n_steps=2)
    rec = WB.walking_peers(g, K, True, log=lambda m: None, with_peers=False, sizes=sizes)
    p = rec["peers"]["scipy_dop853"]
    for key in ("traj_steps_per_s", "touchdown_error", "state_error", "jaxacro_speedup"):
        assert math.isfinite(p[key]) and p[key] >= 0
    assert p["touchdown_error"] <= WB.TARGET_T and p["state_error"] <= WB.TARGET_X
    assert p["jaxacro_speedup"] == pytest.approx(
        rec["jaxacro_traj_steps_per_s"] / p["traj_steps_per_s"]
    )
    assert rec["speedup_vs_scipy"] == pytest.approx(p["jaxacro_speedup"])
    assert math.isfinite(rec["gradient_over_forward"]) and rec["gradient_over_forward"] > 0
    acc = rec["accuracy"]
    assert 0 < acc["touchdown_time_max_err"] < 1e-6 and 0 < acc["state_max_err"] < 1e-5
    assert set(acc["by_u_max"]) == {"none", "10"}
    lines = WB.markdown(rec)
    assert any(line.startswith("| scipy_dop853 |") for line in lines)
