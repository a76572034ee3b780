"""The tracking experiments: simulate's JSON re-integrated independently, CLI errors, the
lowest-level search, Fig. 2 / Fig. 15 and the quick main job (slow)."""

import json

import numpy as np
import pytest

from experiments import common as C
from experiments import reproduce, simulate
from experiments.benchmark import NumpyClosedLoop
from experiments.common import tracking
from jaxacro import reference as R
from jaxacro.model import DEFAULT_PARAMS, Params
from tests.support import closed_loop
from tests.support.run_cli import run_command
from tests.support.table1_gains import GAINS

# RK4 steps of the simulations here: those of the quick main job (test_reproduce_quick), so that
# the rollouts of this file share one compiled program per saturation setting
N_QUICK = reproduce.QUICK_N_STEPS


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    gains = {
        k: {"K": v, "norm": float(np.linalg.norm(v)), "certified": True} for k, v in GAINS.items()
    }
    C.write_gains(d, DEFAULT_PARAMS, gains)
    return d


def _reintegrate(rec):
    """Independent closed loop from the JSON only: params, a, T, K, umax, x0."""
    p = Params.from_dict(rec["params"])
    assert (rec["a"], rec["T"]) == (R.DEFAULT_A, R.DEFAULT_T)
    ref = C.reference(p)  # pseudo_passive_step(p) (cached)
    x0, T, u_max = rec["x"][0], rec["T"], rec["umax"]
    # the core-function closed loop (tests/closed_loop.py) and a second, scalar-Python
    # implementation of the same closed loop (experiments.benchmark)
    return tuple(
        closed_loop.final_state(f, T, x0)
        for f in (closed_loop.rhs(ref, rec["K"], u_max), NumpyClosedLoop(p, ref, rec["K"], u_max))
    )


@pytest.mark.parametrize("umax", ["10", "none"])
def test_simulate_json_reintegrates(out, umax):
    figs = [] if umax == "10" else ["--no-figures"]
    rec = simulate.main(
        [
            "--design",
            "h2-box",
            "--u-max" if umax == "10" else "--umax",
            umax,
            "--n-steps",
            str(N_QUICK),
            "--out",
            str(out),
            *figs,
        ]
    )
    on_disk = json.loads((out / "simulate_h2-box.json").read_text())
    for key in ("K", "umax", "t", "x", "tau", "x_ref", "final_error", "peak_tau", "flags"):
        assert key in on_disk
    assert on_disk["umax"] == (None if umax == "none" else 10.0)
    x, x_ref = np.asarray(on_disk["x"]), np.asarray(on_disk["x_ref"])
    n1 = N_QUICK + 1
    assert x.shape == (n1, 4) and x_ref.shape == (n1, 4) and len(on_disk["t"]) == n1
    assert on_disk["final_error"] == pytest.approx(np.max(np.abs(x[-1] - x_ref[-1])), abs=1e-12)
    np.testing.assert_allclose(x[0, 2:], x_ref[0, 2:] * 1.2, rtol=1e-12)
    np.testing.assert_allclose(x[0, :2], x_ref[0, :2], rtol=1e-12)
    assert on_disk["peak_tau"] == pytest.approx(np.max(np.abs(on_disk["tau"])))
    if umax != "none":
        assert on_disk["peak_tau"] <= 10.0
    assert rec["companion"]["umax"] == (10.0 if umax == "none" else None)
    for x_T in _reintegrate(on_disk):
        err = np.max(np.abs(x_T - x[-1]))
        assert err < 1e-5, err
    if not figs:
        assert (out / "simulate_h2-box.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--design", "nope"], "unknown design"),
        (["--design", "box", "--umax", "-3"], "--umax"),
        (["--design", "box", "--umax", "lots"], "--umax"),
        (["--design", "box", "--params", "/nonexistent.json"], "not found"),
    ],
)
def test_cli_errors(tmp_path, args, message):
    code, stderr = run_command("simulate", [*args, "--out", str(tmp_path)])
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], stderr


def test_lowest_level_search():
    """Non-monotone criterion: the lowest level is where it holds from there on upwards."""

    def ev(u):
        return {"umax": u, "ok": (u >= 7.3) or (2.5 <= u < 3.5)}

    grid = [ev(u) for u in (2.0, 3.0, 4.0, 6.0, 9.0, 12.0)] + [{"umax": None, "ok": True}]
    res = C.lowest_level(grid, "ok", ev, n_bisect=30)
    assert res["level"] == pytest.approx(7.3, abs=1e-6)
    grid[-1]["ok"] = False
    assert C.lowest_level(grid, "ok", ev) is None


def test_figures(out):
    paths = tracking.make_figures(
        DEFAULT_PARAMS, "h2-sampling", out=out, n_frames=4, n_steps=N_QUICK
    )
    assert all(p.stat().st_size > 10_000 for p in paths)
    assert paths[1].suffix == ".gif"


@pytest.mark.slow
def test_reproduce_quick(tmp_path):
    res = reproduce.main(["--quick", "--out", str(tmp_path)])
    readme = (tmp_path / "README.md").read_text()
    for name in C.DESIGNS:
        assert f"simulate_{name}.png" in readme
        assert (tmp_path / f"simulate_{name}.json").exists()
    for fig in ("fig2_singular_set.png", "fig15_walking.gif", "saturation.png"):
        assert fig in readme and (tmp_path / fig).exists()
    assert set(res["saturation"]["designs"]) == set(C.DESIGNS)
    # the project's headline is part of the main job: the Monte-Carlo sweep and certified vs tuned
    for name in ("montecarlo.json", "refine.json", "table1.json", "robustness.json"):
        assert (tmp_path / name).exists()
    assert "Walking robustness scorecard" in readme and "robustness_scores.png" in readme
    wc = json.loads((tmp_path / "walking_cert.json").read_text())  # issue 23, quick sizes
    assert set(wc["designs"]) == {"h2-box", "cycle-h2-box"}
    assert "Certificates the walker honours" in readme and "walking_cert_h2-box.png" in readme
    assert "Monte-Carlo robustness sweep" in readme and "Certified vs tuned" in readme
    assert "h2-prism-paper" in readme
    assert {r["design"] for r in res["montecarlo"]["results"]} == set(C.DESIGNS)
    assert res["refine"]["tuned"]["certified"]
    # every stage's wall time: in run.json under this run and in the README's table, the same
    # numbers (main is called as a function here: the run is finished by cli.run, not by it)
    from experiments.common import cli

    (run,) = json.loads((tmp_path / cli.MANIFEST).read_text())["runs"].values()
    stages = run["stages"]
    assert list(stages) == [*res["timings"]] and "walk" in stages and "readme" in stages
    assert "certify_walking" in stages
    assert all(v > 0 for v in stages.values())
    assert sum(stages.values()) <= run["total_s"] <= sum(stages.values()) + 60
    table = readme.split("## Wall time per stage")[1]
    for name, v in stages.items():
        if name != "readme":  # written before its own time is known
            assert f"| {name} | {v:.1f} |" in table
