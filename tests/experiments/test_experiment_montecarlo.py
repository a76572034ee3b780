"""experiments.montecarlo (moved from tests/lib/test_montecarlo.py): the command's outputs and
errors, and N = 1 against experiments.simulate's run record."""

import json

import numpy as np
import pytest

from jaxacro import montecarlo as mc
from jaxacro import rollout as ro
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

K_TEST = np.array(GAINS["h2-sampling"])  # as tests/lib/test_montecarlo.py
N_STEPS = 128
CFG = ro.MONTE_CARLO.replace(n_steps=N_STEPS)


@pytest.fixture(scope="module")
def ref(ref_1024):
    return ref_1024


@pytest.mark.slow
def test_cli_writes_outputs(tmp_path, capsys):
    from experiments import montecarlo as exp

    rec = exp.main(
        [
            "--designs",
            "h2-box",
            "--n",
            "6",
            "--steps",
            "64",
            "--chunk",
            "4",
            "--umax",
            "none",
            "12",
            "--mismatch",
            "2",
            "--out",
            str(tmp_path),
        ]
    )
    for name in (
        "montecarlo.json",
        "montecarlo.md",
        "montecarlo.npz",
        "montecarlo_cdf.png",
        "montecarlo_success_map.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    js = json.loads((tmp_path / "montecarlo.json").read_text())
    assert [r["u_max"] for r in js["results"]] == ["none", "12"]
    assert js["config"]["mismatch_pct"] == 2.0 and "criterion" in js
    assert 0.0 <= rec["results"][0]["stats"]["success_rate"] <= 1.0


def test_cli_rejects_bad_input(tmp_path):
    from experiments import montecarlo as exp

    with pytest.raises(ValueError, match="--n"):
        exp.main(["--n", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        exp.main(["--designs", "nonsense", "--out", str(tmp_path)])


@pytest.mark.parametrize("u_max", [None, 10.0])
def test_single_trajectory_equals_experiments_simulate(ref, u_max):
    """N = 1 reproduces ``experiments.simulate``'s run record (same rollout, same criterion)."""
    from experiments import common as C

    s = mc.draw(1, seed=2, dq_span=0.2)
    o = mc.evaluate(DEFAULT_PARAMS, ref, K_TEST, s, u_max=u_max, cfg=CFG)
    tr = C.simulate(DEFAULT_PARAMS, ref, K_TEST, s.delta_dq[0], u_max, n_steps=N_STEPS)
    rec = C.run_record(tr, C.reference_on(ref, np.asarray(tr.t)), u_max)
    np.testing.assert_allclose(o.peak_tau[0], rec["peak_tau"], rtol=1e-12)
    np.testing.assert_allclose(o.final_error[0], rec["final_error"], rtol=1e-10)
    np.testing.assert_allclose(o.x0_error[0], rec["initial_error"], rtol=1e-12)
    assert bool(o.success[0]) == rec["tracks"]
