"""Walking, part 2: many steps from perturbed starts, per design; the walking animation.

    python -m experiments.walk [--design NAME] [--steps N] [--quick] [--mismatch PCT]
                               [--seed S] [--mc-n M] [--processes N] [--step-min METRES]
                               --out DIR

Writes DIR/walk.json, DIR/walk.md and the figures DIR/walk_decay.png (error at each impact,
log scale, with ρⁿ), DIR/walk_hist.png (steps survived), DIR/walk_map.png (success over
(δ1, δ2)) and DIR/walk.gif (the walker over ten steps). Study: experiments/common/walk.py;
method: docs/walking.md §9. With --processes N the Monte-Carlo starts are split over N local
processes (jax.distributed; docs/distributed.md for a cluster) and merged: the same walk.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.common import cli
from experiments.common import walk as W
from jaxacro import distributed as dist


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.walk",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--design", default=None, help="one design (default: the paper's five)")
    parser.add_argument("--steps", type=cli.positive_int, default=None, help="steps N (cap)")
    parser.add_argument("--quick", action="store_true", help="fewer steps and MC starts")
    parser.add_argument(
        "--mismatch", type=cli.nonnegative_float, default=0.0, help="plant perturbation ±PCT %%"
    )
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0, help="MC seed")
    parser.add_argument("--mc-n", type=cli.positive_int, default=None, help="MC starts")
    parser.add_argument(
        "--processes",
        type=cli.positive_int,
        default=1,
        help="local launch: split the Monte-Carlo starts over N processes (jax.distributed)",
    )
    parser.add_argument(
        "--step-min",
        type=cli.nonnegative_float,
        default=None,
        help="the guard's minimum step length [m] (docs/walking.md §3); default: one tenth of "
        "the gait's step length 2 l sin a",
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    W.check_mismatch(args.mismatch)
    if args.design is not None:
        W.D.get(args.design)
    if dist.launch_or_join(
        args.processes, "experiments.walk", sys.argv[1:] if argv is None else argv
    ):
        return json.loads((Path(args.out) / "walk.json").read_text())
    out = cli.out_dir(args.out, overwrite=args.overwrite)
    return W.write(
        out,
        args.design,
        args.steps,
        args.quick,
        args.mismatch,
        args.seed,
        args.mc_n,
        step_min=args.step_min,
    )


if __name__ == "__main__":
    cli.run(main)
