"""experiments.robustness: the robustness.json contract of issue 24 on a small run; recorded cases
replayed from the JSON alone by the independent scipy replay of test_disturbances; scores are the
means the contract defines; bad input → one line, exit status 2."""

import json
import math

import numpy as np
import pytest

from experiments import robustness as exp
from experiments.common import robustness as R
from experiments.common import walk as W
from jaxacro.walking.walker import Walker
from tests.lib.test_disturbances import _replay
from tests.support.run_cli import run_command

CRITS = ["mismatch_mH", "delay", "push_backward", "terrain"]
N_STEPS = 3


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("robustness")
    mp = pytest.MonkeyPatch()
    mp.setitem(R.QUICK, "n_starts", 8)
    mp.setitem(R.QUICK, "n_steps", N_STEPS)
    try:
        exp.main(["--quick", "--design", "h2-box", "--criterion", *CRITS, "--out", str(out)])
    finally:
        mp.undo()
    return out, json.loads((out / "robustness.json").read_text())


def test_robustness_json_contract(run):
    out, d = run
    top = {
        "u_max",
        "n_steps",
        "step_min",
        "n_starts",
        "gait",
        "start_spread",
        "seed",
        "control_rate_hz",
        "criteria",
        "designs",
        "cases",
    }
    assert top <= set(d)
    assert d["u_max"] == 10.0 and d["n_steps"] == N_STEPS and d["n_starts"] == 8
    assert d["start_spread"] == 0.05 and d["control_rate_hz"] == 1000.0
    assert d["step_min"] == pytest.approx(0.1 * 2 * 0.25 * math.sin(0.2), rel=1e-12)
    assert {"T", "x0", "w_coeffs", "walker"} <= set(d["gait"])
    assert list(d["criteria"]) == CRITS
    for c in d["criteria"].values():
        assert {"levels", "unit", "definition"} <= set(c)
    e = d["designs"]["h2-box"]
    assert {"K", "tuned", "certificate", "by_criterion", "score"} <= set(e) and not e["tuned"]
    for name, c in e["by_criterion"].items():
        n_levels = len(d["criteria"][name]["levels"])
        assert len(c["success"]) == len(c["on_cycle"]) == n_levels
        assert all(o <= s for s, o in zip(c["success"], c["on_cycle"]))
        assert c["score"] == pytest.approx(np.mean(c["success"]))
        assert all(s in {k / 8 for k in range(9)} for s in c["success"])
    assert e["score"] == pytest.approx(np.mean([c["score"] for c in e["by_criterion"].values()]))
    # level 0 of each disturbance is the undisturbed walk: the same success
    zero = [
        e["by_criterion"][c]["success"][d["criteria"][c]["levels"].index(0)]
        for c in ("delay", "push_backward", "terrain", "mismatch_mH")
    ]
    assert len(set(zero)) == 1
    for crit in CRITS:
        cs = [c for c in d["cases"] if c["criterion"] == crit]
        assert len(cs) >= min(6, len(d["criteria"][crit]["levels"]))
        assert len({json.dumps(c["level"]) for c in cs}) == len(cs)  # spread over the levels
    for f in ("robustness_success.png", "robustness_scores.png", "robustness.md"):
        assert (out / f).stat().st_size > 0


@pytest.mark.parametrize("crit", ["delay", "push_backward", "mismatch_mH"])
def test_cases_replay_from_the_json(run, crit):
    _, d = run
    g = W.default_gait(W.FULL["gait_n"])
    np.testing.assert_allclose(d["gait"]["x0"], np.asarray(g.x0), rtol=0, atol=0)
    K = np.asarray(d["designs"]["h2-box"]["K"])
    cases = [c for c in d["cases"] if c["criterion"] == crit and c["success"] and (c["level"] != 0)]
    assert cases, f"no successful disturbed case of {crit}"
    c = max(cases, key=lambda c: abs(c["level"]))  # the strongest one that walks
    push = (c["push_step"], c["push_time"], c["push_impulse"]) if c["push_step"] else None
    xs, tcs, pushed = _replay(
        g,
        K,
        np.asarray(c["x0"]),
        d["step_min"],
        float(c["rate_hz"]),
        d["n_steps"],
        plant=Walker.from_dict(c["plant"]),
        k_resp=c["k_resp"],
        delay=int(round(c["delay_s"] * float(c["rate_hz"]))),
        push=push,
        terrain=c["terrain_heights"],
        u_max=d["u_max"],
    )
    assert len(tcs) == c["steps_survived"] == d["n_steps"]
    assert pushed == c["push_applied"]


@pytest.mark.parametrize(
    "args, what",
    [
        (["--criterion", "wind"], "--criterion"),
        (["--design", "nope"], "nope"),
        (["--tuned", "/nonexistent.json"], "--tuned"),
    ],
)
def test_bad_input_is_one_line(tmp_path, args, what):
    code, stderr = run_command("robustness", [*args, "--out", str(tmp_path / "o")])
    assert code == 2, stderr
    assert stderr.strip().count("\n") == 0 and what in stderr


def test_cycle_design_is_scored(tmp_path):
    """--design cycle-h2-box scores the cycle-designed gain (here with 0 P-steps: its start's
    gain under the cycle certificate, so the gain must be h2-box's and the record must name the
    cycle LMIs); its scores are the contract's means."""
    mp = pytest.MonkeyPatch()
    mp.setitem(R.QUICK, "n_starts", 6)
    mp.setitem(R.QUICK, "n_steps", N_STEPS)
    mp.setitem(R.CYCLE_DESIGNS, "cycle-h2-box", ("h2-box", 0))
    try:
        args = ["--quick", "--design", "h2-box", "cycle-h2-box", "--criterion", "delay"]
        d = exp.main([*args, "--out", str(tmp_path / "o")])
    finally:
        mp.undo()
    assert list(d["designs"]) == ["h2-box", "cycle-h2-box"]
    c, h = d["designs"]["cycle-h2-box"], d["designs"]["h2-box"]
    assert not c["tuned"] and "cycle LMIs" in c["certificate"]
    np.testing.assert_array_equal(c["K"], h["K"])
    assert c["by_criterion"] == h["by_criterion"]  # the same gain, the same walks
    assert {x["design"] for x in d["cases"]} == {"h2-box", "cycle-h2-box"}
