"""jaxacro.walking.sweep, the walking study's library part: starts from δ, perturbed walkers,
the chunked driver against one unchunked ``walk_batch``, the one ``walks`` (and that a walk that
walks has no flag), ``first_flag``, ``mc_statistics`` by hand, bad input → InputError."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import lmi, polytopes
from jaxacro import walking as Wk
from jaxacro.errors import InputError
from jaxacro.walking import sweep as SW

N = SW.CHUNK_STEPS + 2  # two chunks, the second one cut
DELTAS = np.array([[0.0, 0.0], [0.05, -0.03], [0.2, 0.2], [-0.2, 0.15], [0.15, -0.2], [0.1, 0.1]])


@pytest.fixture(scope="module")
def setup(gait_256, gait_mu):
    K = lmi.h2(polytopes.box(gait_mu).vertices).require().K
    return gait_256, np.asarray(K)


def test_initial_states_and_perturbed_plants(gait_256):
    g = gait_256
    x0 = np.asarray(g.x0)
    x = SW.initial_states(g, DELTAS)
    for d, xi in zip(DELTAS, x, strict=True):
        np.testing.assert_array_equal(xi, [x0[0], x0[1], x0[2] * (1 + d[0]), x0[3] * (1 + d[1])])
    np.testing.assert_array_equal(SW.initial_states(g, DELTAS[1]), x[1:2])
    rel = np.array([[0.1, -0.1, 0.0, 0.2, -0.2], [0.0, 0.0, 0.0, 0.0, 0.0]])
    p = SW.perturbed_plants(g.walker, rel)
    assert p.m.shape == (2,) and float(p.m[0]) == pytest.approx(1.1 * g.walker.m, rel=1e-15)
    assert float(p.I_c[0]) == pytest.approx(1.2 * g.walker.I_c, rel=1e-15)
    np.testing.assert_array_equal(np.asarray(p.g), [g.walker.g] * 2)
    with pytest.raises(InputError, match="deltas"):
        SW.initial_states(g, [[np.nan, 0.0]])
    with pytest.raises(InputError, match="rel"):
        SW.perturbed_plants(g.walker, np.zeros((2, 4)))
    with pytest.raises(InputError, match="g"):
        SW.initial_states(g.walker, DELTAS)


def test_walk_many_in_chunks_is_one_walk_batch_and_walks_has_no_flag(setup):
    g, K = setup
    x0s = SW.initial_states(g, DELTAS)
    res = SW.walk_many(g, K, x0s, 10.0, N, 128)
    r = Wk.walk_batch(g, jnp.asarray(K), jnp.asarray(x0s), 10.0, Wk.WalkConfig(128, max_steps=N))
    s = np.asarray(r.steps_survived)
    np.testing.assert_array_equal(res["steps_survived"], s)
    np.testing.assert_array_equal(res["completed"], np.asarray(r.completed))
    flags = np.stack([np.asarray(f) for f in r.flags], axis=1)
    np.testing.assert_array_equal(res["flags"], flags)
    for i in range(len(DELTAS)):  # alive rows agree; after a failure the state is frozen
        np.testing.assert_allclose(
            res["x_plus"][i, : s[i] + 1], np.asarray(r.x_plus)[i, : s[i] + 1], rtol=0, atol=1e-12
        )
    assert 0 < np.sum(s == N) < len(DELTAS)  # some walk N steps and some fall: not degenerate
    err = np.linalg.norm(np.asarray(r.x_plus) - np.asarray(g.x0), axis=-1)
    flagged = np.any(flags >= 0, axis=1)
    by_hand = (s == N) & ~flagged & (err[:, N] <= 1e-3 * err[:, 0])
    np.testing.assert_array_equal(SW.walks(s, SW.walk_errors(g, np.asarray(r.x_plus)), N), by_hand)
    stats, ok = SW.mc_statistics(g, res, N)
    np.testing.assert_array_equal(ok, by_hand)  # the nominal start (err_0 = 0) is not a walk
    assert stats["walk_rate"] == np.mean(by_hand)
    assert stats["steps_hist"] == np.bincount(s, minlength=N + 1).tolist()


def test_first_flag_is_the_earliest_step_ties_in_flags_order():
    assert SW.first_flag([-1, -1, -1, -1, -1]) == "ok"
    assert SW.first_flag([-1, 3, 3, -1, 1]) == "bad_impact"
    assert SW.first_flag([2, -1, 2, -1, -1]) == "fell"
    assert SW.first_flag([-1, -1, 0, 0, -1]) == "nonfinite"


def test_walks_on_the_tolerance_boundary():
    err = np.array([[1.0, 0.5, 1e-3], [1.0, 0.5, 1.0001e-3], [2.0, 1.0, 2e-3]])
    np.testing.assert_array_equal(SW.walks(np.array([2, 2, 1]), err, 2), [True, False, False])
    assert SW.WALK_TOL == 1e-3
