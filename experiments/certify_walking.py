"""Certificates the walker honours (issue 23; SPEC §14; docs/cycle.md §9): per design, the
validated proof on the real step map (walking.proof), a probabilistic certificate, falsification
by gradient and the empirical all-walk radius, at ±u_max on the default walker and gait.

    python -m experiments.certify_walking [--quick] [--u-max 10] [--design NAME ...] [--seed S]
                                          --out DIR

Writes DIR/walking_cert.json (the contract of issue 23), DIR/walking_cert_detail.json (the
first-order regions, the rounds, the falsification of every claim, timings), DIR/walking_cert.md
(the results-README section) and DIR/walking_cert_<design>.png (the δ-plane: walk outcome on a
δ grid, the first-order, probabilistic and proved regions, the falsification starts). Designs:
every registry design with a gain on the gait and the cycle-designed gain cycle-h2-box
(--quick: h2-box and cycle-h2-box, smaller sizes). Study: experiments/common/certify_walking.py.
"""

from __future__ import annotations

from experiments.common import certify_walking as CW
from experiments.common import cli


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser(
        "experiments.certify_walking", __doc__, quick="smaller samples, two designs"
    )
    parser.add_argument(
        "--u-max", type=cli.positive_float, default=CW.U_MAX, help="torque limit [Nm] (default 10)"
    )
    parser.add_argument("--design", nargs="+", default=None, help="designs (default: all)")
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0, help="seed of the draws")
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    for d in args.design or ():
        CW.check_design(d)
    out = cli.out_dir(args.out, overwrite=args.overwrite)
    return CW.write(out, args.design, args.u_max, args.quick, args.seed)


if __name__ == "__main__":
    cli.run(main)
