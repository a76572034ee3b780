"""experiments.refine (moved from tests/lib/test_refine.py): its defaults are the library's, its
bad arguments, the comparison it writes."""

import numpy as np
import pytest

from jaxacro import lmi
from jaxacro import refine as RF
from tests.support.table1_gains import GAINS

MARGIN_SLACK = 5e-5  # as tests/lib/test_refine.py (measured there)


def test_published_defaults_are_the_library_defaults():
    """The README's comparison ran with lr 0.03, w_track 0.1, γ = 2e-3, 60 steps, 64/256 cases;
    the experiment's command-line defaults are read from the library (one table)."""
    assert RF.RefineConfig().lr == 0.03 and RF.LossConfig().w_track == 0.1
    from experiments import refine as E
    from experiments.common import refine as RFS

    assert (RFS.STUDY.margin, RFS.STUDY.steps, RFS.STUDY.n_train, RFS.STUDY.n_heldout) == (
        2e-3,
        60,
        64,
        256,
    )

    args = E.parse_args(["--out", "x"])
    assert (args.lr, args.w_track, args.margin, args.iterations) == (0.03, 0.1, 2e-3, 60)
    assert (args.train, args.heldout, args.u_max) == (64, 256, 10.0)
    quick = E.parse_args(["--quick", "--out", "x"])
    assert (quick.iterations, quick.train, quick.heldout, quick.start) == (
        30,
        32,
        128,
        "h2-sampling",
    )
    # the older spellings still work
    old = E.parse_args(["--steps", "7", "--umax", "5", "--out", "x"])
    assert (old.iterations, old.u_max) == (7, 5.0)


def test_experiment_rejects_bad_arguments(tmp_path):
    from experiments import refine as E

    with pytest.raises(ValueError):
        E.main(["--steps", "-1", "--out", str(tmp_path)])


@pytest.mark.slow
def test_experiment_writes_the_comparison(tmp_path):
    import json

    from experiments import refine as E

    E.main(
        [
            "--quick",
            "--start",
            "h2-sampling",
            "--steps",
            "2",
            "--train",
            "4",
            "--heldout",
            "6",
            "--out",
            str(tmp_path),
        ]
    )
    doc = json.loads((tmp_path / "refine.json").read_text())
    for key in ("start", "tuned"):
        g = doc[key]
        assert len(g["K"]) == 4 and g["certificate_margin"] > 0 and g["outside_check"]["passed"]
        for f in (
            "peak_tau_mean",
            "peak_tau_max",
            "success_rate",
            "final_error_mean",
            "lowest_saturation",
        ):
            assert f in g["heldout"]
    assert len(doc["history"]["loss"]) == 3
    # the numbers: the start is the Table 1 H2-sampling gain; the margins recomputed from the
    # JSON's (K, Q) by the independent certificate; the tuned gain meets γ; held-out statistics
    # consistent with each other
    np.testing.assert_allclose(doc["start"]["K"], GAINS["h2-sampling"], rtol=1e-5, atol=0)
    hull_v = np.asarray(doc["hull_vertices"])
    assert hull_v.shape == (279, 3)
    for key in ("start", "tuned"):
        g = doc[key]
        c = lmi.certify(np.asarray(g["K"]), hull_v, Q=np.asarray(g["Q"]))
        np.testing.assert_allclose(g["certificate_margin"], c.margin, rtol=1e-8, atol=0)
        h = g["heldout"]
        assert (
            0.0 <= h["success_rate"] <= 1.0 and h["failure_rate"] <= 1.0 - h["success_rate"] + 1e-12
        )
        assert 0.0 < h["peak_tau_mean"] <= h["peak_tau_max"]
        assert h["saturated"]["peak_tau_max"] <= doc["settings"]["u_max"] + 1e-9
    assert doc["tuned"]["certificate_margin"] >= doc["settings"]["margin"] - MARGIN_SLACK
    hist = doc["history"]
    best = doc["starts"]["h2-sampling"]["best_it"]
    assert hist["loss"][best] == min(hist["loss"])
    md = (tmp_path / "refine.md").read_text()
    assert md.count("| h2-sampling | start |") == 1 and md.count("| h2-sampling | tuned |") == 1
