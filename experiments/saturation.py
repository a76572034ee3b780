"""The lowest workable saturation level of each design for the paper's case; docs/method.md §7.

    python -m experiments.saturation [--designs NAME ...] [--delta D1 D2] [--n-grid N] [--n-steps N]
                                   [--params FILE] --out DIR

For each design and u_max the paper's case (δ = 0.2 0.2) is simulated with τ2 saturated to
±u_max. Two criteria (see ``experiments.common``):

  tracks     no flag and ‖x(T) − x_ref(T)‖∞ ≤ ‖x(0) − x_ref(0)‖∞ (the error does not grow over
             the step);
  tolerant   no flag and ‖x_sat(T) − x_unsat(T)‖∞ ≤ 0.1 ‖x(0) − x_ref(0)‖∞ (saturation leaves
             the response nearly unchanged).

The response is not monotone in u_max, so a plain bisection is ill-posed: the lowest workable
level is defined as the smallest L such that the criterion holds for every u_max ≥ L. It is found
on a geometric grid of levels (2 Nm up to the unsaturated peak torque, above which saturation is
inactive) and refined by bisection between the last failing and the first passing grid level.
A design whose unsaturated run fails the criterion has no workable level ("none").

Writes DIR/saturation.json, DIR/saturation.md and DIR/saturation.png (final error against u_max).
"""

from __future__ import annotations

import argparse

from experiments import common as C
from experiments.common import cli
from experiments.common import saturation as SAT


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.saturation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--designs", nargs="+", default=list(C.DESIGNS), metavar="NAME")
    cli.add_delta_argument(parser, C.PAPER_DELTA)
    parser.add_argument(
        "--n-grid", type=cli.positive_int, default=24, help="grid levels (default 24)"
    )
    parser.add_argument(
        "--n-steps",
        type=cli.positive_int,
        default=C.SIM_N_STEPS,
        help=f"RK4 steps (default {C.SIM_N_STEPS})",
    )
    cli.add_params_argument(parser)
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    for name in args.designs:
        C.check_design(name)
    if args.n_grid < 2:
        raise ValueError(f"--n-grid must be at least 2, got {args.n_grid}")
    if args.n_steps < 16:
        raise ValueError(f"--n-steps must be at least 16, got {args.n_steps}")
    args.delta = cli.check_delta(args.delta)
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    res, md = SAT.write(
        out,
        params,
        designs=args.designs,
        delta=tuple(args.delta),
        n_grid=args.n_grid,
        n_steps=args.n_steps,
        gains_dir=out,
    )
    print(md)
    print(f"wrote {out / 'saturation.json'}, {out / 'saturation.md'}, {out / 'saturation.png'}")
    return res


if __name__ == "__main__":
    cli.run(main)
