"""The README's walking quick example runs as printed (at 16 starts and 10 steps), and its walk
rate is that of walking every start alone with ``walking.walk`` and judging it by hand: all steps
completed and ‖x⁺_N − x_ref(0)‖₂ ≤ 1e-3 ‖x⁺_0 − x_ref(0)‖₂ (the walk.json definition)."""

import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import walking

README = Path(__file__).resolve().parents[2] / "README.md"
SIZES = "N, STEPS, CHUNK = 2048, 30, 256"
SMALL = "N, STEPS, CHUNK = 16, 10, 16"


def _quickstart() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    (code,) = [b for b in blocks if "walk_sweep(" in b]
    assert code.count(SIZES) == 1, "the README's sizes line changed: update SIZES here"
    return code.replace(SIZES, SMALL)


@pytest.fixture(scope="module")
def ran():
    ns: dict = {}
    exec(compile(_quickstart(), str(README), "exec"), ns)  # noqa: S102 (the README's own code)
    return ns


def test_readme_walking_quickstart_matches_single_walks(ran):
    g, K, deltas, res, stats = ran["g"], ran["K"], ran["deltas"], ran["res"], ran["stats"]
    n, steps = ran["N"], ran["STEPS"]
    x0 = np.asarray(g.x0)
    starts = np.concatenate([np.tile(x0[:2], (n, 1)), x0[2:] * (1.0 + deltas)], axis=1)
    np.testing.assert_array_equal(res["x_plus"][:, 0], starts)
    cfg = walking.WalkConfig(n_per_step=128, max_steps=steps)
    ok = []
    for x in starts:
        r = walking.walk(g, jnp.asarray(K), jnp.asarray(x), 10.0, cfg)
        e = np.linalg.norm(np.asarray(r.x_plus) - x0, axis=-1)
        ok.append(int(r.steps_survived) == steps and e[-1] <= 1e-3 * e[0])
    assert 0 < sum(ok) < n  # some walk and some do not: the comparison is not degenerate
    np.testing.assert_array_equal(ran["walks"], ok)
    assert stats["walk_rate"] == np.mean(ok)
    assert sum(stats["steps_hist"]) == n and len(stats["steps_hist"]) == steps + 1
    assert stats["peak_tau_p95"] <= 10.0 * (1 + 1e-12)
