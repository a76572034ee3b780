"""The singular set with the reference step (paper Fig. 2) and the walking animation (Fig. 15).

    python -m experiments.figures [--design NAME] [--delta D1 D2] [--u-max U|none]
                                  [--params FILE] --out DIR

Writes DIR/fig2_singular_set.png — s(q) over the (q1, q2) plane, its zero set, the Lemma 2.1
region, the reference step and the actual closed-loop path of design NAME (default h2-sampling)
with and without saturation — and DIR/fig15_walking.gif, the actual Acrobot (design NAME,
saturated at --umax, default 10 Nm) against the reference over the step.
"""

from __future__ import annotations

import argparse

from experiments import common as C
from experiments.common import cli
from experiments.common import tracking as TR


def main(argv: list[str] | None = None) -> list:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.figures",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--design", default="h2-sampling", help=f"one of {', '.join(C.DESIGNS)}")
    cli.add_delta_argument(parser, C.PAPER_DELTA)
    parser.add_argument(
        "--u-max", "--umax", dest="umax", default=str(C.PAPER_UMAX), help="[Nm] or 'none'"
    )
    parser.add_argument(
        "--frames", type=cli.positive_int, default=60, help="GIF frames (default 60)"
    )
    cli.add_params_argument(parser)
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    C.check_design(args.design)
    u_max = C.parse_umax(args.umax)
    if args.frames < 2:
        raise ValueError(f"--frames must be at least 2, got {args.frames}")
    delta = cli.check_delta(args.delta)
    params = cli.load_params(args.params)
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    paths = TR.make_figures(params, args.design, delta, u_max, out, args.frames)
    print("wrote " + ", ".join(str(p) for p in paths))
    return paths


if __name__ == "__main__":
    cli.run(main)
