"""experiments.certify_walking: the walking_cert.json contract of issue 23 on a tiny run; its
numbers against independent computations (the scipy hybrid walker of tests/support re-walks the
recorded worst start, starts sampled in the reported probabilistic region and the corners of the
empirical all-walk box; ε and the δ-box radius from their formulas); bad input → one line,
exit status 2."""

import json
import math

import numpy as np
import pytest

from experiments import certify_walking as exp
from experiments.common import certify_walking as CW
from experiments.common import walk as W
from jaxacro import designs as D
from jaxacro.walking.sweep import WALK_TOL
from tests.support.hybrid_reference import scipy_walk
from tests.support.run_cli import run_command

N_STEPS = 12  # enough for WALK_TOL (ρ^12 ≪ 1e-3 for h2-box, ρ ≈ 0.39)
TINY = {
    "n": 24,
    "n_boundary": 8,
    "n_steps": N_STEPS,
    "screen_n": 24,
    "screen_boundary": 8,
    "screen_rounds": 4,
    "fal_starts": 2,
    "fal_iterations": 1,
    "fal_k": 1,
    "fal_validate": 4,
    "emp_n": 16,
    "emp_bisections": 3,
    "grid": 4,
    "cycle_evaluations": 0,
    "proof_radii": (1e-6,),  # proved for h2-box (docs/validated.md §6.3)
    "chunk": 32,
}
DESIGN = "cycle-h2-box"  # builds its start h2-box on the way


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("certify_walking")
    mp = pytest.MonkeyPatch()
    for k, v in TINY.items():
        mp.setitem(CW.QUICK, k, v)
    try:
        exp.main(["--quick", "--design", DESIGN, "--out", str(out)])
    finally:
        mp.undo()
    return out, json.loads((out / "walking_cert.json").read_text())


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _matrix(P) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    assert P.shape == (4, 4) and np.all(np.isfinite(P))
    return P


def test_contract_keys_and_types(run):
    out, d = run
    assert set(d) == {"u_max", "n_steps", "step_min", "gait", "coordinates", "designs", "run"}
    assert d["u_max"] == 10.0 and d["n_steps"] == N_STEPS
    assert d["step_min"] == pytest.approx(0.1 * 2 * 0.25 * math.sin(0.2), rel=1e-12)
    assert set(d["gait"]) == {"a", "T", "x0", "w_coeffs", "walker"}
    assert set(d["gait"]["walker"]) == {"m", "l", "b", "I_c", "m_H"}
    assert len(d["gait"]["x0"]) == 4 and all(_is_num(v) for v in d["gait"]["w_coeffs"])
    assert isinstance(d["coordinates"], str) and "\n" not in d["coordinates"]
    assert list(d["designs"]) == [DESIGN]
    e = d["designs"][DESIGN]
    assert set(e) == {"K", "x_star", "empirical_all_walk_radius", "proof", "probabilistic",
                      "falsification"}  # fmt: skip
    assert len(e["K"]) == 4 and all(_is_num(k) for k in e["K"])
    assert e["x_star"] == d["gait"]["x0"]
    assert _is_num(e["empirical_all_walk_radius"]) and e["empirical_all_walk_radius"] >= 0
    pf = e["proof"]
    assert set(pf) == {"status", "P", "lambda", "radius_delta", "n_boxes", "seconds",
                       "arithmetic", "assumptions"}  # fmt: skip
    assert pf["status"] == "proved" and pf["assumptions"] == []  # every part validated
    _matrix(pf["P"])
    assert _is_num(pf["lambda"]) and 0 < pf["lambda"] < 1
    assert pf["radius_delta"] == pytest.approx(1e-6, rel=1e-9) and pf["n_boxes"] >= 1
    assert _is_num(pf["seconds"]) and isinstance(pf["arithmetic"], str)
    pr = e["probabilistic"]
    assert set(pr) == {"P", "scale", "radius_delta", "n", "n_boundary", "n_steps", "failures",
                       "epsilon", "beta"}  # fmt: skip
    _matrix(pr["P"])
    assert (pr["n"], pr["n_boundary"], pr["n_steps"]) == (24, 8, N_STEPS)
    assert isinstance(pr["failures"], int) and pr["beta"] == 1e-6
    fa = e["falsification"]
    assert set(fa) == {"n_starts", "iterations", "against", "found_failure", "worst_start",
                       "worst_margin"}  # fmt: skip
    assert (fa["n_starts"], fa["iterations"]) == (2, 1)
    assert "probabilistic" in fa["against"]
    assert any(a.startswith("first_order") for a in fa["against"])
    assert isinstance(fa["found_failure"], bool) and len(fa["worst_start"]) == 4
    assert (out / f"walking_cert_{DESIGN}.png").stat().st_size > 0
    md = (out / "walking_cert.md").read_text()
    assert "| design |" in md and f"proved: δ-radius {pf['radius_delta']:.3g}" in md


def test_epsilon_and_radius_from_their_formulas(run):
    _, d = run
    pr = d["designs"][DESIGN]["probabilistic"]
    if pr["failures"] == 0:
        assert pr["epsilon"] == pytest.approx(math.log(1 / pr["beta"]) / pr["n"], rel=1e-12)
    x0 = np.asarray(d["gait"]["x0"])
    Jx = np.vstack([np.zeros((2, 2)), np.diag(x0[2:])])
    S = Jx.T @ np.asarray(pr["P"]) @ Jx  # the δ-section; a box in an ellipse: its corners
    worst = max(c @ S @ c for c in (np.array([1.0, 1.0]), np.array([1.0, -1.0])))
    assert pr["radius_delta"] == pytest.approx(pr["scale"] / math.sqrt(worst), rel=1e-9)


def _scipy_walks(g, K, x0, n_steps) -> bool:
    """The independent walker's verdict: every step lands and ‖x⁺_N − x*‖ ≤ WALK_TOL‖x⁺_0 − x*‖."""
    try:
        xs, _ = scipy_walk(g, K, x0, 10.0, n_steps, rtol=1e-10, atol=1e-10)
    except RuntimeError:  # no touchdown
        return False
    e = np.linalg.norm(xs - np.asarray(g.x0), axis=1)
    return bool(np.all(np.isfinite(e)) and e[-1] <= WALK_TOL * e[0])


def test_scipy_walker_agrees_with_the_claims(run):
    _, d = run
    g = W.default_gait(W.FULL["gait_n"])
    e = d["designs"][DESIGN]
    K = np.asarray(e["K"])
    fa = e["falsification"]
    assert _scipy_walks(g, K, np.asarray(fa["worst_start"]), N_STEPS) is (not fa["found_failure"])
    # starts uniform in the reported probabilistic region sR (independent sampling)
    pr = e["probabilistic"]
    L = np.linalg.cholesky(np.asarray(pr["P"]))
    rng = np.random.default_rng(123)
    z = rng.standard_normal((3, 4))
    u = z / np.linalg.norm(z, axis=1, keepdims=True) * rng.uniform(size=(3, 1)) ** 0.25
    for ui in u:
        x = np.asarray(g.x0) + pr["scale"] * np.linalg.solve(L.T, ui)
        assert _scipy_walks(g, K, x, N_STEPS)
    # the proved region: starts on its boundary land in λ²R after one step (scipy, tight)
    pf = e["proof"]
    Pp = np.asarray(pf["P"])
    Lp = np.linalg.cholesky(Pp)
    for ui in u:
        e0 = np.linalg.solve(Lp.T, ui / np.linalg.norm(ui))  # e0ᵀ P e0 = 1
        xs, _ = scipy_walk(g, K, np.asarray(g.x0) + e0, 10.0, 1)
        e1 = xs[1] - np.asarray(g.x0)
        assert e1 @ Pp @ e1 <= pf["lambda"] ** 2
    # the empirical all-walk box: its corners are among the starts that all walk
    r = e["empirical_all_walk_radius"]
    assert r > 0  # h2-box walks from 2.5% velocity errors (docs/cycle.md §9)
    for c in ((1, 1), (-1, -1)):
        x = np.asarray(g.x0) * np.array([1, 1, 1 + r * c[0], 1 + r * c[1]])
        assert _scipy_walks(g, K, x, N_STEPS)


def test_every_design_is_known():
    assert set(D.names()) < set(CW.names()) and "cycle-h2-box" in CW.names()


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--design", "nope"], "nope"),
        (["--u-max", "0"], "--u-max"),
        (["--u-max", "-3"], "--u-max"),
        (["--u-max", "nan"], "--u-max"),
    ],
)
def test_bad_input_is_one_line(tmp_path, argv, word):
    code, err = run_command("certify_walking", [*argv, "--out", str(tmp_path / "o")])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and word in lines[0]
    assert not (tmp_path / "o").exists()
