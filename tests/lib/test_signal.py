"""The reference-trajectory protocol (``reference.ReferenceSignal``: ``T``, ``drive(t)``,
``state(t)``): a ``Reference`` is one and the rollout takes it without a wrapper."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import reference as R
from jaxacro import rollout as RO
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS
from tests.support.table1_gains import GAINS

CFG = RO.RolloutConfig(n_steps=256)


@pytest.fixture(scope="module")
def ref():
    return R.pseudo_passive_step(n_steps=256)


def test_a_reference_is_a_signal(ref):
    assert isinstance(ref, R.ReferenceSignal)
    assert RO.ReferenceSignal is R.ReferenceSignal and RO.Drive is R.Drive
    t = jnp.asarray(0.37 * ref.T)
    d = ref.drive(t)
    np.testing.assert_array_equal(d.xi, R.reference_xi(ref, t))
    assert float(d.w) == 0.0
    np.testing.assert_array_equal(ref.state(t), R.reference_state(ref, t))
    assert not isinstance(object(), R.ReferenceSignal)


class _Shifted:
    """A user's signal (not a Reference, no wrapper): the step with a constant feed-forward."""

    def __init__(self, ref, w):
        self.ref, self.w = ref, w

    @property
    def T(self):
        return self.ref.T

    def drive(self, t):
        return R.Drive(R.reference_xi(self.ref, t), self.w + jnp.zeros_like(t))

    def state(self, t):
        return R.reference_state(self.ref, t)


jax.tree_util.register_pytree_node(
    _Shifted, lambda s: ((s.ref, s.w), None), lambda _, c: _Shifted(*c)
)


def test_rollout_takes_the_reference_as_it_takes_the_old_wrapper(ref):
    """The same numbers, bit for bit, as the wrapper the rollout used to put around it, and a
    user's signal with w_ref = 0 gives them too."""
    K = GAINS["h2-box"]
    x0s = RO.initial_state(ref, np.array([[0.2, 0.2], [-0.1, 0.15]]))
    direct = RO.rollout_batch(DEFAULT_PARAMS, ref, K, x0s, cfg=CFG, u_max=10.0)
    wrapped = RO.rollout_batch(DEFAULT_PARAMS, RO.StepSignal(ref), K, x0s, cfg=CFG, u_max=10.0)
    user = RO.rollout_batch(DEFAULT_PARAMS, _Shifted(ref, 0.0), K, x0s, cfg=CFG, u_max=10.0)
    for a, b, c in zip(*map(jax.tree_util.tree_leaves, (direct, wrapped, user)), strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    moved = RO.rollout_batch(DEFAULT_PARAMS, _Shifted(ref, 3.0), K, x0s, cfg=CFG, u_max=10.0)
    assert float(jnp.max(jnp.abs(moved.x[:, -1] - direct.x[:, -1]))) > 1e-3  # w_ref acts


def test_rollout_refuses_what_is_not_a_signal(ref):
    with pytest.raises(InputError, match="ref"):
        RO.rollout(DEFAULT_PARAMS, object(), GAINS["h2-box"], np.zeros(4), cfg=CFG)
