"""Polytopes around μ(t) (docs/method.md §5): containment, vertex counts, minimal prism."""

import numpy as np
import pytest

from jaxacro import polytopes


@pytest.fixture(scope="module")
def mu(paper_mu):
    return paper_mu  # μ(t) of the default step at 279 samples (tests/conftest.py)


def test_box_has_8_vertices_and_contains_samples(mu):
    b = polytopes.box(mu)
    assert b.n_vertices == 8
    assert np.all(polytopes.contains(b.vertices, mu))
    np.testing.assert_allclose(b.vertices.min(0), mu.min(0), rtol=0, atol=0)
    np.testing.assert_allclose(b.vertices.max(0), mu.max(0), rtol=0, atol=0)


@pytest.mark.parametrize("normalised", [True, False])
def test_prism_contains_every_sample_and_is_minimal(mu, normalised):
    p = polytopes.prism(mu, normalised=normalised)
    assert p.n_vertices == 6
    assert np.all(polytopes.contains(p.vertices, mu))
    # 0.1% smaller square no longer contains every sample: h is the smallest (bisection)
    v = polytopes._prism_vertices(mu, 0.999 * p.half_width, normalised)
    assert not np.all(polytopes.contains(v, mu))
    # the square lies in the plane μ2 = μ2(T/2)
    np.testing.assert_allclose(p.vertices[2:, 1], mu[139, 1], rtol=0, atol=1e-15)


def test_prism_inside_box_when_normalised(mu):
    p = polytopes.prism(mu)
    b = polytopes.box(mu)
    assert p.half_width <= 1.0
    assert np.all(polytopes.contains(b.vertices, p.vertices, rtol=1e-9))


def test_hull_contains_samples_and_counts(mu):
    h = polytopes.hull(mu)
    assert np.all(polytopes.contains(h.vertices, mu))
    # most samples are vertices (the μ curve is strongly twisted, docs/method.md §5)
    assert h.n_vertices > 0.9 * mu.shape[0]
    # simplicial hull in general position: Euler F = 2V − 4
    assert h.n_facets == 2 * h.n_vertices - 4
    # at the default parameters every one of the 279 samples is a vertex (Table 1 reports them)
    assert (h.n_samples, h.n_vertices, h.n_facets) == (279, 279, 554)
    # the vertices are samples, in their order along the curve
    np.testing.assert_array_equal(h.vertices, mu)


def test_contains_rejects_outside_point(mu):
    b = polytopes.box(mu)
    out = mu.max(0) + np.array([1e-6, 0.0, 0.0])
    assert not polytopes.contains(b.vertices, out)[0]


def test_bad_samples_raise():
    with pytest.raises(polytopes.PolytopeError, match="shape"):
        polytopes.box(np.zeros((3, 3)))
    with pytest.raises(polytopes.PolytopeError, match="non-finite"):
        polytopes.hull(np.full((10, 3), np.nan))
