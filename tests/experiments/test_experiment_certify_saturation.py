"""experiments.certify_saturation (moved from tests/lib/test_satcert.py): the JSON contract."""

import json

import numpy as np

from tests.support.table1_gains import GAINS


def test_experiment_contract(tmp_path, paper_ref):  # paper_ref: the cached step, built once
    """experiments.certify_saturation writes the JSON keys of the contract, re-checkable."""
    from experiments import certify_saturation as CS

    argv = ["--designs", "h2-box", "--polytope", "prism", "--n-check", "4", "--n-mc", "4"]
    argv += ["--no-walking"]  # the walking part: tests/lib/test_walk_cert.py
    CS.main(argv + ["--cert-samples", "129", "--out", str(tmp_path)])
    rec = json.loads((tmp_path / "saturation_cert.json").read_text())
    J = np.array(rec["J"])
    assert J.shape == (4, 2)
    d = rec["designs"]["h2-box"]
    b = d["by_u_max"]["10"]
    for kind in ("linear", "sector"):
        c = b[kind]
        assert set(c) >= {"P", "rate", "radius"}
        q = [c["radius"] ** 2 * float(v @ np.array(c["P"]) @ v) for v in (J @ [[1, 1], [1, -1]]).T]
        assert max(q) < 1
    assert set(b["plant_check"]) >= {"n", "success_rate"} and b["plant_check"]["n"] == 8
    assert (tmp_path / "saturation_cert.md").exists()
    assert (tmp_path / "saturation_cert_h2-box.png").exists()
    np.testing.assert_allclose(np.array(d["K"]), GAINS["h2-box"], rtol=1e-4, atol=0)
