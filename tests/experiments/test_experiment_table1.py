"""experiments.table1 (moved from tests/lib/test_lmi.py): the Table 1 command and its errors."""

import numpy as np
import pytest

from tests.support.table1_gains import GAINS, gain_rtol


@pytest.mark.slow
def test_table1_experiment(tmp_path):
    """The Table 1 script: JSON keys, every design certified, the paper's order of norms."""
    import json

    from experiments import table1

    table1.main(["--out", str(tmp_path), "--no-figures"])
    t = json.loads((tmp_path / "table1.json").read_text())
    d = t["designs"]
    paper = ("box", "prism", "h2-box", "h2-prism", "h2-sampling")
    assert set(d) == set(paper) | {"prism-paper", "h2-prism-paper"}
    assert set(t["designs_min_norm"]) == {"box-min-norm", "prism-min-norm"}
    for e in d.values():
        assert len(e["K"]) == 4 and e["certified"] and e["margin"] > 0
    n = [d[k]["norm"] for k in paper]
    assert n == sorted(n, reverse=True)
    # the Table 1 gains of the shared test table (to the solver builds' reproducibility)
    for k in paper:
        np.testing.assert_allclose(d[k]["K"], GAINS[k], rtol=gain_rtol(k), atol=0)
    assert t["hull"] == {"n_samples": 279, "n_vertices": 279, "n_facets": 554}
    assert t["prism_paper"]["samples_outside"] == 206 and t["prism_paper"]["half_width"] == 0.31
    for k in ("prism-paper", "h2-prism-paper"):
        assert d[k]["hull_certified"] and d[k]["hull_margin"] > 0
    assert (tmp_path / "table1.md").exists()
    # the numbers: norms of the gains, the μ ranges of docs/method.md §4
    for name, e in d.items():
        np.testing.assert_allclose(e["norm"], np.linalg.norm(e["K"]), rtol=1e-14, atol=0)
    np.testing.assert_allclose(
        t["mu_range"]["min"], [-1.99986, 1.29662, -0.19900], rtol=0, atol=1e-5
    )
    np.testing.assert_allclose(t["mu_range"]["max"], [1.99986, 1.53516, 0.19900], rtol=0, atol=1e-5)


def test_table1_bad_params_file(tmp_path, capsys):
    from experiments import table1

    bad = tmp_path / "p.json"
    bad.write_text('{"m1": 1.0}')
    with pytest.raises(SystemExit) as exc:
        table1.main(["--params", str(bad), "--out", str(tmp_path)])
    assert exc.value.code != 0
    assert "missing parameter" in capsys.readouterr().err
