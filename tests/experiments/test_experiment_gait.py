"""experiments.gait: the gait.json contract, re-checked from the JSON alone; clean CLI errors."""

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from experiments import gait as exp
from experiments.common import gait as GS
from jaxacro.walking.walker import Walker
from tests.support import walker_physics as wp
from tests.support.run_cli import run_command


@pytest.mark.slow
def test_gait_json_contract_and_periodicity_from_the_json(tmp_path):
    exp.main(["--quick", "--out", str(tmp_path)])
    d = json.loads((tmp_path / "gait.json").read_text())
    assert {"walker", "gait", "designs"} <= set(d)
    assert {"m", "l", "b", "I_c", "m_H", "g", "theta"} <= set(d["walker"])
    keys = {"a", "T", "x0", "w_coeffs", "tau_peak", "impact_energy_loss", "periodicity_residual"}
    assert keys | {"impulse"} <= set(d["gait"]) and set(d["gait"]["impulse"]) == {"Fx", "Fy"}
    assert set(GS.DESIGNS) == set(d["designs"])
    for name, e in d["designs"].items():
        want = {"K", "certified", "rho_autodiff", "rho_fd", "rho_linear", "eigenvalues"}
        assert want <= set(e), name
        if e["K"] is not None:
            np.testing.assert_allclose(e["rho_fd"], e["rho_autodiff"], rtol=1e-6)
            np.testing.assert_allclose(e["rho_linear"], e["rho_autodiff"], rtol=1e-6)
            assert len(e["eigenvalues"]) == 4
    # from the JSON alone: integrate x0 for T and apply an independent impact map
    w = Walker.from_dict({k: d["walker"][k] for k in ("m", "l", "b", "I_c", "m_H", "g")})
    g = d["gait"]
    f = wp.gait_field(w, g["w_coeffs"])
    sol = solve_ivp(f, (0, g["T"]), g["x0"], method="DOP853", rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(wp.impact_conservation(w, sol.y[:, -1]), g["x0"], atol=1e-6, rtol=0)
    for name in ("gait.md", "gait_step.png", "gait_mu_hull.png", "gait_eigenvalues.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_bad_walker_file_is_one_line_and_status_2(tmp_path):
    bad = tmp_path / "w.json"
    bad.write_text(json.dumps({"m": 1.0, "l": 0.25, "b": 0.5, "I_c": 0.0, "m_H": 3.0}))
    code, stderr = run_command("gait", ["--walker", str(bad), "--out", str(tmp_path)])
    assert code == 2
    assert stderr.strip().count("\n") == 0 and "must not exceed" in stderr
