"""The rollout's singular-set flag trips exactly where |s(q)| crosses s_min (s = det Φ2 / d11,
paper (24)); |s| along the trajectory is recomputed independently with coords.singularity."""

import jax
import numpy as np
import pytest

from jaxacro import coords
from jaxacro import rollout as RO
from tests.support.table1_gains import GAINS

K = np.array(GAINS["h2-sampling"])
N = 1024  # RK4 steps of every rollout here (one compilation)


@pytest.fixture(scope="module")
def ref(ref_1024):
    return ref_1024  # R.pseudo_passive_step(n_steps=1024) (tests/conftest.py)


def _trajectory(ref, x0, n_steps, s_min=0.1):
    """Call site of the rollout (s_min is a static setting: each value compiles once)."""
    return RO.rollout(ref.params, ref, K, x0, cfg=RO.RolloutConfig(n_steps=n_steps, s_min=s_min))


def _min_abs_s(ref, x0, n_steps, s_min):
    """The rollout summary's min |s| over the RK4 stage states."""
    cfg = RO.RolloutConfig(n_steps=n_steps, s_min=s_min)
    return float(RO.rollout(ref.params, ref, K, x0, cfg=cfg, save="summary").min_abs_s)


def _run(ref, x0, n_steps, s_min):
    """(node states (N+1, 4), singular flag)."""
    tr = _trajectory(ref, x0, n_steps, s_min)
    return np.asarray(tr.x), bool(tr.flags.singular)


def _abs_s(ref, xs):
    return np.abs(np.asarray(jax.vmap(lambda x: coords.singularity(ref.params, x[:2]))(xs)))


def _first_frozen(x):
    """Index of the last moving node (the state is frozen after a flag trips), or None."""
    frozen = np.flatnonzero(np.all(x[1:] == x[:-1], axis=1))
    return int(frozen[0]) if frozen.size else None


@pytest.mark.parametrize("rel", [1e-9, -1e-9])
def test_flag_at_the_initial_state(ref, rel):
    """x0 = x_ref(0), where |s| increases along the step: s_min just above |s(x0)| flags (and
    freezes) at once, just below it does not."""
    x0 = ref.x[0]
    s0 = float(_abs_s(ref, x0[None])[0])
    x, singular = _run(ref, x0, N, s0 * (1 + rel))
    if rel > 0:
        assert singular and _first_frozen(x) == 0
    else:
        assert _first_frozen(x) != 0 and not np.array_equal(x[1], x[0])


@pytest.mark.parametrize("s_min", [1.0, 0.1])
def test_flag_where_the_trajectory_crosses_s_min(ref, s_min):
    """A slow stance leg (δ = (−0.2, 0.15)) drives the loop to s(q) = 0: every node before the
    freeze has |s| ≥ s_min, the last one lies within a few steps' change of |s| above it."""
    x0 = RO.initial_state(ref, (-0.2, 0.15))
    x, singular = _run(ref, x0, N, s_min)
    min_s = _min_abs_s(ref, x0, N, s_min)
    assert singular
    k = _first_frozen(x)
    assert k is not None and k > 100
    s = _abs_s(ref, x[: k + 1])
    ds = float(np.max(np.abs(np.diff(s))))  # the largest change of |s| over one step
    assert np.all(s >= s_min), (s.min(), s_min)
    assert s[-1] <= s_min + 3 * ds, (s[-1], s_min, ds)
    # the rollout's min |s| over the stage states: just below s_min at the trip
    assert s_min - 3 * ds <= min_s < s_min


def test_flag_threshold_on_the_stage_minimum(ref):
    """Moving s_min across the trajectory's minimum of |s| switches the flag (zero error)."""
    x0 = ref.x[0]
    m = _min_abs_s(ref, x0, N, 0.1)
    assert 4.4 < m < 4.62  # |s| along the reference: 4.51–4.62
    assert _run(ref, x0, N, m * (1 + 1e-9))[1]
    assert not _run(ref, x0, N, m * (1 - 1e-9))[1]


def test_fell_flag_where_the_stance_leg_crosses_the_ground(ref):
    """A state tipping over (q1 = −1.4, dq1 = −8): the fell flag trips where |q1| crosses π/2
    (the hip at height l1 cos q1 = 0); s_min tiny so that only this flag can trip."""
    x0 = np.array([-1.4, np.pi + 0.5, -8.0, 0.0])
    tr = _trajectory(ref, x0, N, s_min=1e-6)
    assert bool(tr.flags.fell) and not bool(tr.flags.singular)
    x = np.asarray(tr.x)
    k = _first_frozen(x)
    assert k is not None
    q1 = np.abs(x[: k + 1, 0])
    dq1 = float(np.max(np.abs(np.diff(q1))))  # the largest change of q1 over one step
    assert np.all(q1 < np.pi / 2)
    assert q1[-1] >= np.pi / 2 - 3 * dq1, (q1[-1], dq1)


def test_nonfinite_flag_freezes_an_overflowing_state(ref):
    """Velocities of 1e100 overflow (dq² = inf, then inf − inf): the nonfinite flag trips, the
    state is frozen at the last finite one, and nothing else is flagged for it."""
    x0 = np.array([0.1, np.pi + 0.3, 1e100, 0.0])
    tr = _trajectory(ref, x0, N)
    assert bool(tr.flags.nonfinite) and not bool(tr.flags.fell | tr.flags.singular)
    x = np.asarray(tr.x)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(np.asarray(tr.tau)))
    np.testing.assert_array_equal(x, np.broadcast_to(x0, x.shape))
