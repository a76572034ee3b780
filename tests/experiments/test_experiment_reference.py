"""The reference experiment's output contract (reference.json keys, clean CLI errors)."""

import json

import numpy as np
import pytest

from experiments import reference as exp
from tests.support.run_cli import run_command


def test_reference_json_contract(tmp_path):
    exp.main(["--out", str(tmp_path)])
    d = json.loads((tmp_path / "reference.json").read_text())
    assert {"params", "a", "T", "sigma0", "x0", "xT", "mu_lo", "mu_hi"} <= set(d)
    assert set(d["params"]) == {"m1", "m2", "l1", "l2", "I1", "I2", "g"}
    assert len(d["x0"]) == len(d["xT"]) == 4 and len(d["mu_lo"]) == len(d["mu_hi"]) == 3
    assert np.all(np.array(d["mu_lo"]) < np.array(d["mu_hi"]))
    # the numbers at the default parameters (docs/method.md §10, μ ranges §4)
    assert d["sigma0"] == pytest.approx(2.77200, abs=1e-5)
    np.testing.assert_allclose(d["x0"][:2], [-d["a"], np.pi + 2 * d["a"]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d["x0"][2:], [4.2154, -6.8537], rtol=0, atol=1e-4)
    np.testing.assert_allclose(d["mu_lo"], [-1.99986, 1.29662, -0.19900], rtol=0, atol=1e-5)
    np.testing.assert_allclose(d["mu_hi"], [1.99986, 1.53516, 0.19900], rtol=0, atol=1e-5)
    assert 0.5 < d["tau_peak"] < 0.63
    # time-reversal symmetry: dq(T) = dq(0)
    np.testing.assert_allclose(d["xT"][2:], d["x0"][2:], rtol=0, atol=1e-8)
    # x(T) is the mirror of x(0)
    np.testing.assert_allclose(d["xT"][:2], [d["a"], np.pi - 2 * d["a"]], rtol=0, atol=1e-8)
    assert (tmp_path / "reference.png").stat().st_size > 10_000


def test_invalid_params_exit_nonzero_with_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"m1": 4.0, "m2": 1.0, "l1": 0.25, "l2": 0.25, "I1": -0.3, "I2": 0.01})
    )
    code, stderr = run_command("reference", ["--params", str(bad), "--out", str(tmp_path)])
    assert code != 0
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "I1 must be positive" in lines[0]
    assert "Traceback" not in stderr
