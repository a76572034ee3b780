"""Gains shared by the tests (no test here)."""

# The Table 1 gains at the default parameters (u = K e), as table1.json writes them (CLARABEL),
# so that the rollout and Monte-Carlo tests do not depend on the LMI layer;
# tests/lib/test_designs.py checks that the design registry reproduces them. Box and prism come from
# quadratic stabilisation (feasibility), the H2 designs from box, prism and hull. The box gain is
# the highest (‖K‖ ≈ 1.07e5).
GAINS = {
    "box": [-95074.60294981812, -48345.68449897788, -5097.187984623226, -119.43797033533764],
    "prism": [-46861.577232663585, -26647.712025501496, -3130.224795423876, -117.06442165567441],
    "h2-box": [-19282.834554816756, -9782.355739294735, -955.8759852400406, -43.73505424904749],
    "h2-prism": [-8906.987544933576, -4961.152376149892, -543.6171329795606, -32.988447427011636],
    "h2-sampling": [
        -3345.1553746418203,
        -2005.9351201612465,
        -296.5426522260111,
        -24.3738615776847,
    ],
}

# The designs on the paper's hand-sized prism (h = 0.31), same conventions.
PAPER_PRISM_GAINS = {
    "prism-paper": [
        -18229.04441158529,
        -11430.286042334728,
        -1566.9328798612912,
        -72.31404129585891,
    ],
    "h2-prism-paper": [
        -3873.1886741940416,
        -2304.459649224389,
        -321.603682621326,
        -25.381226755697462,
    ],
}

# How closely a fresh build reproduces these gains, by LMI kind. An H2 design is the unique
# optimum of its SDP: builds agree to 2e-7 relative (the solver's tolerance). Quadratic
# stabilisation is a feasibility problem: any point of the LMI set is an answer, and which one the
# interior-point method returns depends on the build (clarabel 0.11.1 / cvxpy 1.9.4 / numpy 2.4
# moved box by 1.8e-5 and prism by 1.05e-3 relative against the builds that wrote the table); the
# tests check those by their certificate too. A wrong polytope, LMI or margin moves gains by O(1).
GAIN_RTOL = {"quadratic": 3e-3, "h2": 1e-6}


def gain_rtol(name: str) -> float:
    """The reproduction tolerance of a design's gain (by its LMI kind)."""
    from jaxacro import designs

    return GAIN_RTOL[designs.get(name).lmi]
