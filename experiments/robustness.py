"""The walking robustness scorecard of SPEC §13: every design × criterion × level.

    python -m experiments.robustness [--quick] [--design NAME ...] [--criterion NAME ...]
                                     [--seed S] [--tuned REFINE_JSON] [--tune] [--processes N]
                                     --out DIR

Writes DIR/robustness.json, DIR/robustness.md (the results-README section) and the figures
DIR/robustness_success.png (success against level, one panel per criterion, one line per
design) and DIR/robustness_scores.png (the scores). Study: experiments/common/robustness.py;
method: docs/robustness.md. --tuned adds the tuned walking gains of a refine.json
(experiments.refine --objective walking). --tune adds the gain tuned for the scorecard from
box ("box-robust", docs/robustness.md §4: a certified random search and a projected descent on
other seeds, every candidate and iterate certified on the start's hull LMIs), evaluated beside
its start. With --processes N
the walks are split over N local processes (jax.distributed) and merged: the same
robustness.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.common import cli
from experiments.common import robustness as R
from jaxacro import distributed as dist
from jaxacro.errors import InputError


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.robustness",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="fewer starts, steps and designs")
    parser.add_argument(
        "--design",
        nargs="+",
        default=None,
        help="designs (default: the registry's; also the cycle-designed cycle-h2-box)",
    )
    parser.add_argument("--criterion", nargs="+", default=None, help="criteria (default: all)")
    parser.add_argument("--seed", type=cli.nonnegative_int, default=0, help="seed of the draws")
    parser.add_argument("--tuned", default=None, help="refine.json with tuned walking gains")
    parser.add_argument(
        "--tune",
        action="store_true",
        help="add gains tuned for the scorecard (<start>-robust, certified; docs/robustness.md §4)",
    )
    parser.add_argument(
        "--processes",
        type=cli.positive_int,
        default=1,
        help="local launch: split the walks over N processes (jax.distributed)",
    )
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    for c in args.criterion or ():
        if c not in R.CRITERIA:
            raise InputError(f"--criterion {c!r}: not one of {', '.join(R.CRITERIA)}")
    for d in args.design or ():
        R.check_design(d)
    if args.tuned is not None and not Path(args.tuned).is_file():
        raise InputError(f"--tuned {args.tuned!r}: no such file")
    if dist.launch_or_join(
        args.processes, "experiments.robustness", sys.argv[1:] if argv is None else argv
    ):
        return json.loads((Path(args.out) / "robustness.json").read_text())
    out = cli.out_dir(args.out, overwrite=args.overwrite)
    return R.write(
        out, args.design, args.criterion, args.quick, args.seed, args.tuned, tune=args.tune
    )


if __name__ == "__main__":
    cli.run(main)
