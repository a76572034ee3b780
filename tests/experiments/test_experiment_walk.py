"""experiments.walk: the walk.json contract; recorded cases re-simulated from the JSON alone by an
independent hybrid integrator (scipy solve_ivp with event location, hand-derived dynamics, the
conservation-law impact map, the reference ODE integrated alongside); Monte-Carlo statistics
reproducible for a seed; bad input → one line, exit status 2."""

import json

import jax
import numpy as np
import pytest

from experiments import walk as exp
from experiments.common import walk as W
from jaxacro import coords
from jaxacro import distributed as dist
from jaxacro.walking import gait as G
from jaxacro.walking import sweep as SW
from jaxacro.walking.walker import Walker
from tests.support import walker_physics as wp
from tests.support.run_cli import run_command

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


def _independent_walk(d, K, x0, u_max, n_steps):
    """(steps survived, post-impact states, why it stopped) from the JSON alone: the event-
    located walker of ``walker_physics`` with the recorded step_min (SPEC §11 guard)."""
    w = Walker.from_dict(d["gait"]["walker"])
    x_ref0 = np.asarray(d["gait"]["x0"])
    c = np.asarray(d["gait"]["w_coeffs"])
    T = d["gait"]["T"]
    f = wp.tracking_field(w, c, K, jax.jit(lambda x: coords.to_xi(w, x)), u_max)
    xs, _, _, why = wp.hybrid_walk(
        w, f, x0, x_ref0, 1.5 * T, d["step_min"], n_steps, rtol=1e-10, atol=1e-10
    )
    return len(xs) - 1, xs, why


def test_recorded_cases_resimulated_independently(run):
    _, d = run
    e = d["designs"]["h2-box"]
    K = np.asarray(e["K"])
    x_ref0 = np.asarray(d["gait"]["x0"])
    for c in e["cases"]:
        if c["steps_survived"] < N_STEPS and c["u_max"] is None:
            continue  # unsaturated, that run needs > 100 Nm: solve_ivp takes minutes on it
        x0 = x_ref0 * np.array([1, 1, 1 + c["delta"][0], 1 + c["delta"][1]])
        s, xs, _ = _independent_walk(d, K, x0, c["u_max"], N_STEPS)
        errs = np.linalg.norm(xs - x_ref0, axis=-1)
        if c["steps_survived"] < N_STEPS:
            # δ = (0.2, 0.2) at ±10 Nm lands short twice (at step_min, the foot below the
            # ground), then the stance leg falls forward and the swing leg swings over: an
            # impact with F_y or the lift-off speed near 0, whose sign the step size decides
            # (RK4 at T/128 flags it, T/1024 and DOP853 do not). Both must fail; the steps
            # both completed agree.
            assert s < N_STEPS, (c["delta"], c["u_max"])
            n = min(len(c["err_per_step"]), len(errs))
            np.testing.assert_allclose(c["err_per_step"][:n], errs[:n], rtol=1e-4, atol=1e-4)
            continue
        assert s == c["steps_survived"], (c["delta"], c["u_max"])
        # RK4 with T/128 steps; first order across saturation kinks; the reference grid at T/256
        atol = 1e-5 if c["u_max"] is None else 1e-4
        np.testing.assert_allclose(c["err_per_step"], errs, rtol=1e-4, atol=atol)


def test_recorded_starts_replayed_independently(run):
    """walk.json "starts": the contract, and three recorded Monte-Carlo starts at ±10 Nm
    replayed from the JSON alone (the same steps survived, the same post-impact states); no
    recorded impact has a step shorter than step_min."""
    _, d = run
    assert d["n_steps"] == N_STEPS and 0 < d["step_min"] < 0.1
    starts = d["starts"]
    assert len(starts) == 2 * MC_N  # MC_N < 64: every start, unsaturated and at ±10 Nm
    w = Walker.from_dict(d["gait"]["walker"])
    for st in starts:
        assert set(st) == {
            "design",
            "u_max",
            "K",
            "x0",
            "steps_survived",
            "walks",
            "status",
            "x_plus",
        }
        assert st["design"] == "h2-box" and len(st["K"]) == 4 and len(st["x0"]) == 4
        xp = np.asarray(st["x_plus"])
        assert xp.shape == (st["steps_survived"] + 1, 4)
        assert (st["status"] == "ok") == (st["steps_survived"] == N_STEPS)
        assert st["status"] in {"ok", *W.Wk.Flags._fields}
        if st["walks"]:
            assert st["steps_survived"] == N_STEPS
        # post-impact: the step just taken was −l (sin(q1⁺ + q2⁺) + sin q1⁺) long
        steps = -w.l * (np.sin(xp[1:, 0] + xp[1:, 1]) + np.sin(xp[1:, 0]))
        assert np.all(steps >= d["step_min"] - 1e-9)
    # a start that fails may fail a step earlier or later in the other walker (its last impact
    # is a short landing with F_y or the lift-off speed near 0, decided by the step size); one
    # that completes the N steps must complete them there too, through the same states
    for st in [st for st in starts if st["u_max"] == 10.0][:3]:
        x0 = np.asarray(st["x0"])
        s, xs, _ = _independent_walk(d, np.asarray(st["K"]), x0, 10.0, N_STEPS)
        assert (s == N_STEPS) == (st["steps_survived"] == N_STEPS)
        if s == N_STEPS:
            np.testing.assert_allclose(np.asarray(st["x_plus"]), xs, rtol=0, atol=1e-4)


def test_montecarlo_statistics_reproducible_for_a_seed(run):
    _, d = run
    rec = d["designs"]["h2-box"]
    g = G.solve_gait(n_steps=d["gait"]["n_steps"])
    K = np.asarray(rec["K"])
    sample = W.MC.draw(MC_N, SEED, dq_span=W.MC_SPAN)
    other = W.MC.draw(MC_N, SEED + 1, dq_span=W.MC_SPAN)
    assert not np.allclose(sample.delta_dq, other.delta_dq)
    nps = d["config"]["n_per_step"]
    res = SW.walk_sweep(g, K, sample.delta_dq, None, N_STEPS, nps, MC_N)
    stats, _ = SW.mc_statistics(g, res, N_STEPS)
    assert stats == rec["montecarlo"]["by_u_max"]["none"]


@pytest.mark.parametrize(
    "args, what",
    [(["--mismatch", "50"], "--mismatch"), (["--design", "nope"], "unknown design")],
)
def test_bad_input_is_one_line_and_status_2(tmp_path, args, what):
    code, stderr = run_command("walk", [*args, "--out", str(tmp_path / "o")])
    assert code == 2, stderr
    assert stderr.strip().count("\n") == 0 and what in stderr


def _as_two_processes(fn, n):
    """``distributed.map_sharded`` as two processes would run it: two blocks of the padded
    batch (the padding rows repeat row n − 1, as ``shard_rows`` pads), each walked alone."""
    half = -(-n // 2)
    blocks = [np.minimum(np.arange(lo, lo + half), n - 1) for lo in (0, half)]
    outs = [fn(b) for b in blocks]
    return {k: np.concatenate([o[k] for o in outs])[:n] for k in outs[0]}


def test_walking_sweep_split_over_processes_is_that_of_one(run, monkeypatch):
    """The walking Monte-Carlo (``--processes N``) split by rows into two blocks, each walked
    in its own padded chunks, merges into the one-process outcomes: the same steps survived
    and flags, the states and times to rounding. (The launch and the cross-process gather are
    those of tests/experiments/test_distributed.py.)"""
    _, d = run
    g = W.default_gait(d["config"]["gait_n"])
    K = np.asarray(d["designs"]["h2-box"]["K"])
    n, chunk = 13, 16  # odd n: the second block is padded; chunk 16 as in the fixture's sweep
    sample = W.MC.draw(n, SEED, dq_span=W.MC_SPAN, mismatch=0.0)
    args = (g, K, sample.delta_dq, 10.0, N_STEPS, d["config"]["n_per_step"], chunk)
    one = SW.walk_sweep(*args)
    monkeypatch.setattr(dist, "map_sharded", _as_two_processes)
    two = SW.walk_sweep(*args)
    assert sorted(two) == sorted(one)
    for k in ("steps_survived", "completed", "flags"):
        np.testing.assert_array_equal(two[k], one[k], err_msg=k)
    # a row's last bits depend on its place in the compiled batch (XLA's vectorised loops):
    # the located touchdown times differ by a few ulp, so the floats agree to rounding
    for k in ("x_plus", "peak_tau", "t_touchdown"):
        np.testing.assert_allclose(two[k], one[k], rtol=1e-12, atol=1e-14, err_msg=k)
    assert len(set(one["steps_survived"].tolist())) > 1  # some fall, some walk: not degenerate
