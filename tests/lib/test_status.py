"""One status for every certificate type of the core (``jaxacro.errors.Status``).

A table (optax's alias_test pattern): each certificate type of the single-step core, with one
certified and one failing instance, each made by the library's own function where it can fail
(an impossible decay rate, a solver stopped after one iteration, an open-loop gain). Every row
checks that ``status`` is a ``Status`` member that serialises to today's JSON string,
``.certified`` agrees with it, and ``.require()`` returns the instance or raises the status's
error.
"""

import json

import numpy as np
import pytest

from jaxacro import activeset, designs, lmi, polytopes, projection, satcert
from jaxacro import reference as R
from jaxacro.errors import JaxacroError, LMIError, Status

ONE_ITERATION = dict(max_iter=1)  # CLARABEL stops at once: no usable point


@pytest.fixture(scope="module")
def s():
    ref = R.pseudo_passive_step(n_steps=256)
    _, mu = R.mu_samples(ref, 40)
    box = polytopes.box(mu)
    res = lmi.h2(box.vertices)
    return {
        "ref": ref,
        "mu": mu,
        "box": box,
        "v": box.vertices,
        "res": res.require(),
        "J": satcert.initial_error_map(ref),
        "sat": satcert.saturation_model(ref, 10.0),
    }


def _lmi_result(s, ok):
    opts = None if ok else ONE_ITERATION
    return lmi.h2(s["v"], max_passes=1 if not ok else 4, solver_opts=opts)


def _certificate(s, ok):
    K = s["res"].K if ok else np.zeros(4)  # the open loop has eigenvalues at 0: no decay
    return lmi.certify(K, s["v"], s["mu"], Q=s["res"].Q)


def _projection(s, ok):
    pr = projection.Projector(s["v"], s["res"].Q, s["res"].Y)
    p = pr.project(s["res"].K * 1.05, s["res"].Q, force_sdp=True)
    # the projector raises rather than return a failed solve: the failing row is the same
    # answer with the status a failed solve would carry
    return p if ok else p._replace(status=Status.SOLVER_ERROR)


def _active_set(s, ok):
    return activeset.h2(s["v"], solver_opts=None if ok else ONE_ITERATION)


def _ellipsoid(s, ok):
    rate = satcert.DEFAULT_RATE if ok else 1e4  # no ellipsoid decays at 10⁴/s under ±10 Nm
    return satcert.certify_linear(s["res"].K, s["v"], s["J"], s["sat"], rate=rate)


def _check(s, ok):
    c = satcert.certify_linear(s["res"].K, s["v"], s["J"], s["sat"]).require()
    rate = c.rate if ok else 1e4
    return satcert.check(c.K, c.P, s["v"], s["J"], s["sat"], rate, c.radius)


def _built(s, ok):
    b = designs.build("h2-box", s["mu"])
    if ok:
        return b
    return b._replace(certificate=_certificate(s, False))  # a gain its certificate refuses


ROWS = {
    "lmi.LMIResult": _lmi_result,
    "lmi.Certificate": _certificate,
    "projection.Projection": _projection,
    "activeset.ActiveSetResult": _active_set,
    "satcert.EllipsoidCertificate": _ellipsoid,
    "satcert.Check": _check,
    "designs.Built": _built,
}


@pytest.mark.parametrize("ok", [True, False], ids=["certified", "failing"])
@pytest.mark.parametrize("name", ROWS)
def test_every_certificate_type_has_one_status(s, name, ok):
    inst = ROWS[name](s, ok)
    st = inst.status
    assert type(st) is Status
    assert json.dumps({"status": st}) == json.dumps({"status": st.value})  # today's strings
    assert isinstance(inst.certified, bool) and inst.certified is ok
    assert st.ok is ok
    if ok:
        assert inst.require() is inst
    else:
        with pytest.raises(st.error) as info:
            inst.require()
        assert isinstance(info.value, LMIError) and isinstance(info.value, JaxacroError)
        assert st.value in str(info.value)


def test_the_table_covers_every_certificate_type_of_the_core():
    """Every class of the core with a ``require`` method is a row of the table."""
    import inspect

    core = (activeset, designs, lmi, projection, satcert)
    found = set()
    for mod in core:
        for cname, cls in vars(mod).items():
            if inspect.isclass(cls) and cls.__module__ == mod.__name__ and hasattr(cls, "require"):
                found.add(f"{mod.__name__.split('.')[-1]}.{cname}")
    walking = {n for n in found if n.split(".")[1] in _WALKING_CERTIFICATES}
    assert found - walking == set(ROWS)


# satcert's walking certificates move to jaxacro.walking.certify with their own table
_WALKING_CERTIFICATES = {
    "AcrossImpact",
    "StepMapCertificate",
    "ScheduledCertificate",
    "WalkCheck",
    "StepMapCheck",
}
