"""The vectorisable float64 sin/cos/arctan of jaxacro.fastmath against numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxacro import fastmath
from jaxacro.errors import InputError


def test_sincos_matches_numpy():
    x = np.concatenate([np.linspace(-1e3, 1e3, 400_001), [0.0, np.pi, -np.pi, 2 * np.pi]])
    s, c = jax.jit(fastmath.sincos)(jnp.asarray(x))
    np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=4e-16)
    np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=4e-16)


def test_arctan_matches_numpy_to_2_ulp():
    z = np.concatenate(
        [
            np.linspace(-5.0, 5.0, 200_001),
            np.geomspace(1e-300, 1e300, 2001),
            -np.geomspace(1e-300, 1e300, 2001),
            [0.0, 0.41421356237309503, 2.414213562373095, 1.0, -1.0],
        ]
    )
    a = np.asarray(jax.jit(fastmath.arctan)(jnp.asarray(z)))
    want = np.arctan(z)
    assert np.all(np.abs(a - want) <= 2 * np.spacing(np.abs(want)) + 1e-300)


def test_fastmath_derivatives_are_exact():
    x = jnp.linspace(-7.0, 7.0, 101)
    ds = jax.vmap(jax.grad(lambda v: fastmath.sincos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: fastmath.sincos(v)[1]))(x)
    da = jax.vmap(jax.grad(fastmath.arctan))(x)
    np.testing.assert_allclose(ds, np.cos(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(da, 1 / (1 + np.asarray(x) ** 2), rtol=1e-15)


def test_chosen_per_backend(monkeypatch):
    """Off the CPU (forced here with JAXACRO_FASTMATH=native) sincos and arctan are the
    backend's own functions and materialise is the identity; on the CPU the polynomials. Fresh
    lambdas: each choice is traced anew, and the caches are cleared after."""
    x = jnp.linspace(-20.0, 20.0, 1001)
    assert fastmath.use_polynomials() == (jax.default_backend() == "cpu")
    try:
        for choice in ("native", "poly"):
            monkeypatch.setenv(fastmath.ENV_CHOICE, choice)
            hlo = jax.jit(lambda v: fastmath.sincos(v)).lower(x).as_text()
            assert ("sine" in hlo) == (choice == "native")
            s, c = jax.jit(lambda v: fastmath.sincos(v))(x)
            a = jax.jit(lambda v: fastmath.arctan(v))(x)
            m = jax.jit(lambda v: fastmath.materialise(v))(x)
            np.testing.assert_allclose(s, np.sin(x), rtol=0, atol=4e-16)
            np.testing.assert_allclose(c, np.cos(x), rtol=0, atol=4e-16)
            np.testing.assert_allclose(a, np.arctan(x), rtol=5e-16, atol=0)
            np.testing.assert_array_equal(m, x)
        monkeypatch.setenv(fastmath.ENV_CHOICE, "fast")
        with pytest.raises(InputError, match="JAXACRO_FASTMATH"):
            fastmath.use_polynomials()
    finally:
        jax.clear_caches()


def test_kernel_jit_vector_widths_give_the_same_rollout(monkeypatch):
    """``kernel_jit`` compiles per choice of ``compiler_options``: on the CPU the 256- and 512-bit
    builds of the batched rollout agree to rounding (graded DOP853 and RK4, 16 trajectories),
    under an outer trace the options are left to the outer jit (no error), and a bad
    JAXACRO_VECTOR_WIDTH is refused in one line."""
    from jaxacro import designs, model
    from jaxacro import reference as R
    from jaxacro import rollout as ro

    P = model.DEFAULT_PARAMS
    ref = R.pseudo_passive_step(P, n_steps=512)
    K = designs.gain("h2-sampling", ref)
    x0 = ro.initial_state(ref, np.random.default_rng(1).uniform(-0.1, 0.1, (16, 2)))
    cfgs = (ro.RolloutConfig(n_steps=8, method="dop853", grading=5.0), ro.RolloutConfig(n_steps=64))
    out = {}
    for width in ("256", "512"):
        monkeypatch.setenv(fastmath.ENV_VECTOR_WIDTH, width)
        want = {"xla_cpu_prefer_vector_width": int(width)} if jax.default_backend() == "cpu" else {}
        assert fastmath.compiler_options() == want
        out[width] = [ro.rollout_batch(P, ref, K, x0, cfg=c, save="trajectory").x for c in cfgs]
    for a, b in zip(out["256"], out["512"]):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    loss = jax.jit(
        lambda k: ro.rollout_batch(P, ref, k, x0, cfg=cfgs[1], save="summary").x_err_final.sum()
    )
    assert np.isfinite(float(loss(K)))
    monkeypatch.setenv(fastmath.ENV_VECTOR_WIDTH, "1024")
    with pytest.raises(InputError, match="JAXACRO_VECTOR_WIDTH"):
        fastmath.compiler_options()
