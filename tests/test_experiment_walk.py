"""experiments.walk: the walk.json contract; recorded cases re-simulated from the JSON alone by an
independent hybrid integrator (scipy solve_ivp with event location, hand-derived dynamics, the
conservation-law impact map, the reference ODE integrated alongside); Monte-Carlo statistics
reproducible for a seed; bad input → one line, exit status 2."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import walker_physics as wp
from run_cli import run_command
from scipy.integrate import solve_ivp

from experiments import walk as exp
from experiments.common import walk as W
from jaxacro import coords
from jaxacro import distributed as dist
from jaxacro import gait as G
from jaxacro.walker import Walker

N_STEPS = 5
MC_N = 16
SEED = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("walk")
    argv = ["--quick", "--design", "h2-box", "--steps", str(N_STEPS), "--mc-n", str(MC_N)]
    exp.main([*argv, "--seed", str(SEED), "--out", str(out)])
    return out, json.loads((out / "walk.json").read_text())


def test_walk_json_contract(run):
    out, d = run
    assert {"designs", "nominal"} <= set(d)
    assert set(d["nominal"]) >= {"drift_per_step"} and d["nominal"]["drift_per_step"] < 1e-6
    assert list(d["designs"]) == ["h2-box"]
    e = d["designs"]["h2-box"]
    assert {"K", "rho", "cases", "montecarlo"} <= set(e) and len(e["K"]) == 4
    assert 0 < e["rho"] < 1
    assert len(e["cases"]) == 4
    seen = set()
    for c in e["cases"]:
        assert set(c) == {
            "delta",
            "u_max",
            "steps_survived",
            "err_per_step",
            "peak_tau_per_step",
            "flags",
        }
        seen.add((tuple(c["delta"]), c["u_max"]))
        s = c["steps_survived"]
        assert len(c["err_per_step"]) == s + 1
        assert len(c["peak_tau_per_step"]) == min(s + 1, N_STEPS)
        if c["u_max"] is not None:
            assert max(c["peak_tau_per_step"]) <= c["u_max"] * (1 + 1e-12)
        assert (s < N_STEPS) == any(v is not None for v in c["flags"].values())
    assert seen == {((0.2, 0.2), None), ((0.2, 0.2), 10.0), ((0.0, 0.2), None), ((0.0, 0.2), 10.0)}
    mc = e["montecarlo"]
    assert mc["n"] == MC_N and mc["mismatch"] == 0.0 and set(mc["by_u_max"]) == {"none", "10"}
    for s in mc["by_u_max"].values():
        assert set(s) == {"walk_rate", "steps_hist", "peak_tau_median", "peak_tau_p95"}
        h = s["steps_hist"]
        assert len(h) == N_STEPS + 1 and sum(h) == MC_N  # computed: one count per start
        assert 0 <= s["walk_rate"] <= h[-1] / MC_N
    for name in ("walk.md", "walk_decay.png", "walk_hist.png", "walk_map.png", "walk.gif"):
        assert (out / name).stat().st_size > 1000, name


def _independent_walk(d, K, delta, u_max, n_steps):
    """(steps survived, errors ‖x⁺ₙ − x_ref(0)‖ for n = 0 … survived) from the JSON alone."""
    w = Walker.from_dict(d["gait"]["walker"])
    x_ref0 = np.asarray(d["gait"]["x0"])
    c = np.asarray(d["gait"]["w_coeffs"])
    T = d["gait"]["T"]
    f = wp.tracking_field(w, c, K, jax.jit(lambda x: coords.to_xi(w, x)), u_max)

    def ahead(t, z):
        return np.sin(z[0]) + np.sin(z[0] + z[1])

    def height(t, z):
        return np.cos(z[0]) + np.cos(z[0] + z[1])

    def fell(t, z):
        return np.pi / 2 - abs(z[0])

    height.direction = -1  # every down-crossing; touchdown is the first with the foot ahead
    fell.terminal = True
    tol = dict(method="DOP853", rtol=1e-10, atol=1e-10)
    x = x_ref0 * np.array([1, 1, 1 + delta[0], 1 + delta[1]])
    errs = [np.linalg.norm(x - x_ref0)]
    for _ in range(n_steps):
        z0 = np.concatenate([x, x_ref0])
        b = solve_ivp(f, (0.0, 1.5 * T), z0, events=[height, fell], **tol)
        valid = [z for z in b.y_events[0] if ahead(0.0, z) > 0]
        if not valid:  # fell or no touchdown before 1.5 T
            break
        x_minus = valid[0][:4]
        x_plus = wp.impact_conservation(w, x_minus)
        # the ground's impulse (linear momentum change) must push up; the old foot must lift
        before, _ = wp.bodies_of_state(w, x_minus)
        after, _ = wp.bodies_of_state(w, x_plus)
        F = wp.linear_momentum(after) - wp.linear_momentum(before)
        phi2, dphi2 = x_plus[0] + x_plus[1], x_plus[2] + x_plus[3]
        v_old_foot = after[1][3] + w.l * dphi2 * wp.de(phi2)
        if F[1] <= 0 or v_old_foot[1] <= 0:
            break
        x = x_plus
        errs.append(np.linalg.norm(x - x_ref0))
    return len(errs) - 1, np.array(errs)


def test_recorded_cases_resimulated_independently(run):
    _, d = run
    e = d["designs"]["h2-box"]
    K = np.asarray(e["K"])
    # Falls: δ = (0.2, 0.2) brings the swing foot to the ground only as the legs pass each other
    # (q2 = π: foot height and x_sw both 0), where which crossing counts as touchdown is decided
    # by rounding; both integrators must see it fail, the step it is flagged at may differ.
    # Unsaturated, that run needs > 100 Nm, where solve_ivp at this tolerance takes minutes.
    for c in e["cases"]:
        if c["steps_survived"] < N_STEPS and c["u_max"] is None:
            continue
        s, errs = _independent_walk(d, K, c["delta"], c["u_max"], N_STEPS)
        if c["steps_survived"] < N_STEPS:
            assert s < N_STEPS, (c["delta"], c["u_max"])
            np.testing.assert_allclose(c["err_per_step"][:2], errs[:2], rtol=1e-4, atol=1e-4)
            continue
        assert s == c["steps_survived"], (c["delta"], c["u_max"])
        # RK4 with T/128 steps; first order across saturation kinks; the reference grid at T/256
        atol = 1e-5 if c["u_max"] is None else 1e-4
        np.testing.assert_allclose(c["err_per_step"], errs, rtol=1e-4, atol=atol)


def test_montecarlo_statistics_reproducible_for_a_seed(run):
    _, d = run
    rec = d["designs"]["h2-box"]
    g = G.solve_gait(n_steps=d["gait"]["n_steps"])
    K = np.asarray(rec["K"])
    sample = W.MC.draw(MC_N, SEED, dq_span=W.MC_SPAN)
    other = W.MC.draw(MC_N, SEED + 1, dq_span=W.MC_SPAN)
    assert not np.allclose(sample.delta_dq, other.delta_dq)
    nps = d["config"]["n_per_step"]
    res = W._mc(g, K, sample, sample.plant_rel[:, :5], 0.0, None, N_STEPS, nps, MC_N)
    stats, _ = W.mc_statistics(g, res, N_STEPS)
    assert stats == rec["montecarlo"]["by_u_max"]["none"]


@pytest.mark.parametrize(
    "args, what",
    [(["--mismatch", "50"], "--mismatch"), (["--design", "nope"], "unknown design")],
)
def test_bad_input_is_one_line_and_status_2(tmp_path, args, what):
    code, stderr = run_command("walk", [*args, "--out", str(tmp_path / "o")])
    assert code == 2, stderr
    assert stderr.strip().count("\n") == 0 and what in stderr


def test_two_processes_walk_the_starts_of_one(run, tmp_path):
    """--processes 2 (jax.distributed, two local CPU processes, each walking its block of the
    Monte-Carlo starts) writes the walk.json of the one-process run: every statistic equal."""
    _, one = run
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root), JAX_PLATFORMS="cpu")
    for k in (dist.ENV_COORDINATOR, dist.ENV_NUM_PROCESSES, dist.ENV_PROCESS_ID):
        env.pop(k, None)
    argv = ["--quick", "--design", "h2-box", "--steps", str(N_STEPS), "--mc-n", str(MC_N)]
    argv += ["--seed", str(SEED), "--processes", "2", "--out", str(tmp_path / "two")]
    cmd = [sys.executable, "-m", "experiments.walk", *argv]
    proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    two = json.loads((tmp_path / "two" / "walk.json").read_text())
    assert one["processes"] == 1 and two["processes"] == 2
    assert two["designs"] == one["designs"] and two["nominal"] == one["nominal"]
    hist = one["designs"]["h2-box"]["montecarlo"]["by_u_max"]["none"]["steps_hist"]
    assert sum(hist) == MC_N
