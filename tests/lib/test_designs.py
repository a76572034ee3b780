"""The design registry (docs/method.md §5–§6): every row builds and is certified, the paper's
five reproduce the shared table of gains, and the paper's hand-sized prism."""

import numpy as np
import pytest

from jaxacro import designs as D
from jaxacro import lmi, polytopes
from jaxacro.errors import InputError
from tests.support.table1_gains import GAINS, PAPER_PRISM_GAINS, gain_rtol


@pytest.fixture(scope="module")
def mu(paper_mu):
    return paper_mu  # μ(t) of the default step at D.N_SAMPLES samples (tests/conftest.py)


@pytest.fixture(scope="module")
def built(mu):
    return D.build_all(D.names(), mu)


@pytest.fixture(scope="module")
def hull(mu):
    return polytopes.hull(mu)


@pytest.mark.parametrize("name", D.names())
def test_every_row_builds_and_is_certified(built, mu, name):
    b = built[name]
    assert b.design.name == name and b.polytope.n_vertices == b.result.n_vertices
    assert b.result.status.ok and b.K.shape == (4,)
    # the certificate of the registry, and once more from K and Q alone
    assert b.certificate.certified and b.certificate.margin > 0
    again = lmi.certify(b.K, b.polytope.vertices, mu, Q=b.result.Q)
    assert again.certified and again.margin == b.certificate.margin


@pytest.mark.parametrize("name", D.PAPER_DESIGNS + tuple(PAPER_PRISM_GAINS))
def test_registry_reproduces_the_table_of_gains(built, name):
    want = (GAINS | PAPER_PRISM_GAINS)[name]
    np.testing.assert_allclose(built[name].K, want, rtol=gain_rtol(name), atol=0)
    assert built[name].certificate.certified


def test_registry_names_and_errors():
    assert D.PAPER_DESIGNS == ("box", "prism", "h2-box", "h2-prism", "h2-sampling")
    assert set(GAINS) == set(D.PAPER_DESIGNS)
    for d in D.REGISTRY.values():
        assert d.polytope in D.POLYTOPES and d.lmi in D.LMIS
        hash(d)  # rows are hashable
    with pytest.raises(InputError, match="unknown design 'nope'.*h2-sampling"):
        D.get("nope")
    with pytest.raises(InputError, match="unknown polytope"):
        D.polytope("sphere", np.zeros((5, 3)))


def test_gain_for_parameters_equals_the_built_gain(built):
    """``gain(name, params)`` builds the default step itself: the same gain."""
    from jaxacro.model import DEFAULT_PARAMS

    np.testing.assert_array_equal(D.gain("h2-prism", DEFAULT_PARAMS), built["h2-prism"].K)


def test_paper_prism(built, mu, hull):
    """h = 0.31: 206 of the 279 samples lie outside the prism; the design's own P = Q⁻¹ still
    certifies both gains on the hull (its 279 vertices and every sample).

    The paper's printed Table 1 gains are not stored in this repository, so the identification
    "H2-prism-paper = the paper's H2-prism to about 0.1%" cannot be re-checked here. What is
    checked: the paper's qualitative claim that H2 on its prism is close to H2-sampling
    (docs/method.md §8) holds for the hand-sized prism (‖K‖ within 20%) but not for the
    auto-sized one (a factor 2.6)."""
    for name in ("prism-paper", "h2-prism-paper"):
        b = built[name]
        assert b.polytope.half_width == polytopes.PAPER_PRISM_HALF_WIDTH == 0.31
        inside = polytopes.contains(b.polytope.vertices, mu)
        assert np.sum(~inside) == 206
        c = lmi.certify(b.K, hull.vertices, mu, Q=b.result.Q)
        assert c.certified and c.margin > 1e-3
    n = {k: np.linalg.norm(built[k].K) for k in ("h2-prism-paper", "h2-prism", "h2-sampling")}
    assert 1.0 < n["h2-prism-paper"] / n["h2-sampling"] < 1.2
    assert n["h2-prism"] / n["h2-sampling"] > 2.5
    # the same vertices as the auto-sized construction at h = 0.31
    v = polytopes._prism_vertices(mu, 0.31, True)
    np.testing.assert_array_equal(built["prism-paper"].polytope.vertices, v)


@pytest.mark.parametrize("name", ["prism-paper", "h2-box"])
def test_the_built_certificate_checks_every_sample(built, mu, name):
    """A Built's certificate is the check at the polytope's vertices and at every μ sample (on the
    paper's hand-sized prism 206 of them lie outside it): the worst sample and the margin,
    recomputed here with scipy's generalised eigenvalues (M v = λ P v, P = Q⁻¹)."""
    import scipy.linalg as sla

    from jaxacro.errordyn import B_ERR, error_matrices

    b = built[name]
    P = np.linalg.inv(b.result.Q)

    def worst(points):
        A = error_matrices(np.asarray(points)) + B_ERR @ np.asarray(b.K)[None]
        return min(-sla.eigh(a.T @ P + P @ a, P, eigvals_only=True).max() for a in A)

    worst_sample, worst_vertex = worst(mu), worst(b.polytope.vertices)
    c = b.certificate
    assert c.n_checked == len(b.polytope.vertices) + len(mu)
    np.testing.assert_allclose(c.worst_sample, worst_sample, rtol=1e-6, atol=0)
    np.testing.assert_allclose(c.worst_vertex, worst_vertex, rtol=1e-6, atol=0)
    np.testing.assert_allclose(c.margin, min(worst_sample, worst_vertex), rtol=1e-6, atol=0)
