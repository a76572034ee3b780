"""The gait as a reference of the rollout (``rollout.ReferenceSignal``, shared with the
pseudo-passive step): ``T``, ``drive(t)`` and ``state(t)`` give what the gait's grid holds at its
nodes, ξ_ref = T(x_ref) between them, w_ref the gait's polynomial; the one-step rollout takes the
gait as it is, with the same result as through ``walking.GaitSignal``."""

import jax.numpy as jnp
import numpy as np

from jaxacro import coords, lmi, polytopes, walking
from jaxacro import rollout as ro


def test_gait_drive_and_state_at_the_nodes_and_between(gait_256):
    g = gait_256
    assert float(g.T) == float(g.t[g.n_step])
    c = np.asarray(g.w_coeffs)
    for k in (0, 1, 37, g.n_step // 2, g.n_step):
        t = float(g.t[k])
        d = g.drive(t)
        np.testing.assert_allclose(np.asarray(g.state(t)), np.asarray(g.x[k]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(d.xi), np.asarray(g.xi[k]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(float(d.w), np.polyval(c[::-1], t), rtol=1e-13, atol=1e-13)
    for t in np.linspace(0.013, float(g.T) - 0.01, 7):  # between nodes: ξ_ref(t) ≈ T(x_ref(t))
        xi_of_x = np.asarray(coords.to_xi(g.walker, g.state(t)))
        np.testing.assert_allclose(np.asarray(g.drive(t).xi), xi_of_x, rtol=0, atol=1e-7)


def test_rollout_takes_the_gait_as_its_reference(gait_256, gait_mu):
    g = gait_256
    K = lmi.h2(polytopes.box(gait_mu).vertices).require().K
    x0 = jnp.asarray(np.asarray(g.x0) * np.array([1.0, 1.0, 1.05, 0.95]))
    cfg = ro.RolloutConfig(n_steps=256)
    direct = ro.rollout(g.walker, g, K, x0, cfg=cfg)
    wrapped = ro.rollout(g.walker, walking.GaitSignal(g), K, x0, cfg=cfg)
    np.testing.assert_array_equal(np.asarray(direct.x), np.asarray(wrapped.x))
    nominal = ro.rollout(g.walker, g, K, g.x0, cfg=cfg)  # on the reference: stays on it
    np.testing.assert_allclose(
        np.asarray(nominal.x[-1]), np.asarray(g.x[g.n_step]), rtol=0, atol=1e-6
    )
