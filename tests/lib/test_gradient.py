"""Tests of jaxacro.gradient: forward and reverse mode give the same gradient of a batch loss with
respect to K, and both match central finite differences (docs/performance.md §4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import gradient, rollout
from jaxacro import reference as R
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS as P
from tests.support.table1_gains import GAINS

CFG = rollout.RolloutConfig(n_steps=64)  # short rollouts: the same code path as the long ones
K0 = np.asarray(GAINS["h2-sampling"])


@pytest.fixture(scope="module")
def case():
    ref = R.pseudo_passive_step(P, n_steps=256)
    deltas = np.random.default_rng(3).uniform(-0.15, 0.15, size=(6, 2))
    x0s = rollout.initial_state(ref, deltas)

    def loss(K, x0s):
        """The benchmark's loss: mean squared final error plus a little of the peak torque."""
        s = rollout.rollout_batch(P, ref, K, x0s, cfg=CFG, save="summary")
        return jnp.mean(jnp.sum(s.e_final**2, axis=-1)) + 1e-3 * jnp.mean(s.peak_tau), s.flags

    return loss, x0s


def test_forward_equals_reverse_and_finite_differences(case):
    loss, x0s = case
    K = jnp.asarray(K0)
    vg = {m: jax.jit(gradient.value_and_grad(loss, m, has_aux=True)) for m in gradient.MODES}
    (v_r, _), g_r = vg["reverse"](K, x0s)
    (v_f, flags_f), g_f = vg["forward"](K, x0s)
    np.testing.assert_allclose(v_f, v_r, rtol=1e-13, atol=0)
    assert not np.any(np.asarray(flags_f.failed))  # a smooth loss: no trajectory is frozen
    np.testing.assert_allclose(g_f, g_r, rtol=1e-9, atol=0)
    # central differences, relative steps (K spans 24 … 3·10³; truncation O(h²)); the values
    # come from the compiled forward-mode program (no further compilation)
    dK = 1e-5 * np.abs(K0)
    fd = []
    for i in range(4):
        e = np.zeros(4)
        e[i] = dK[i]
        (up, _), _ = vg["forward"](K + e, x0s)
        (down, _), _ = vg["forward"](K - e, x0s)
        fd.append(float(up - down) / (2 * dK[i]))
    np.testing.assert_allclose(g_f, fd, rtol=1e-6, atol=0)


@pytest.mark.parametrize("mode", gradient.MODES)
def test_grad_of_a_closed_form(mode):
    """f(K, c) = Σ c_i K_i³ + K_0 K_1: ∇f = 3 c K² + (K_1, K_0, 0, 0)."""
    K, c = np.array([1.5, -2.0, 0.25, 3.0]), np.array([1.0, 2.0, -1.0, 0.5])
    g = gradient.grad(lambda K, c: jnp.sum(c * K**3) + K[0] * K[1], mode)(jnp.asarray(K), c)
    np.testing.assert_allclose(g, 3 * c * K**2 + [K[1], K[0], 0, 0], rtol=1e-15, atol=0)


def test_unknown_mode_is_refused():
    with pytest.raises(InputError, match="mode must be one of reverse, forward"):
        gradient.value_and_grad(lambda K: K.sum(), "backward")
