"""Gains shared by the tests (no test here)."""

# The Table 1 gains at the default parameters (u = K e), hard-coded so that these tests do not
# depend on the LMI layer: box and prism from quadratic stabilisation (feasibility, CLARABEL),
# the H2 designs on box, prism and hull. The box gain is the highest (‖K‖ ≈ 1.07e5).
GAINS = {
    "box": [-95074.60294981812, -48345.68449897788, -5097.187984623226, -119.43797033533764],
    "prism": [-46861.577232663585, -26647.712025501496, -3130.224795423876, -117.06442165567441],
    "h2-box": [-19282.83455482, -9782.35573929, -955.87598524, -43.73505425],
    "h2-prism": [-8906.98754493, -4961.15237615, -543.61713298, -32.98844743],
    "h2-sampling": [-3345.15468392, -2005.93546863, -296.54269549, -24.37386805],
}
