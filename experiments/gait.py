"""Walking, part 1: the periodic gait of the two-leg walker and its Poincaré stability per design.

    python -m experiments.gait [--quick] [--walker FILE] [--a A] [--T T] [--degree D] --out DIR

Writes DIR/gait.json, DIR/gait.md and the figures DIR/gait_step.png (q, dq, τ_ref over one step
and across the impact), DIR/gait_mu_hull.png (μ(t) with its convex hull) and
DIR/gait_eigenvalues.png (the return-map eigenvalues of each design inside the unit circle).
Method: docs/walking.md.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from experiments.common import cli
from experiments.common import gait as GS
from jaxacro.errors import SolverError
from jaxacro.walking import gait as G
from jaxacro.walking.walker import DEFAULT_WALKER, Walker


def _walker(path: str | None) -> Walker:
    if path is None:
        return DEFAULT_WALKER
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"walker file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"walker file {path} is not valid JSON: {err}") from None
    except OSError as err:
        raise ValueError(f"--walker {path}: cannot read it ({err.strerror or err})") from None
    return Walker.from_dict(d)


def main(argv: list[str] | None = None) -> dict:
    parser = cli.parser("experiments.gait", __doc__, quick="coarser grid, fewer μ samples")
    parser.add_argument("--walker", metavar="FILE", default=None, help="JSON {m, l, b, I_c, m_H}")
    parser.add_argument(
        "--a", type=cli.finite_float, default=G.DEFAULT_GAIT_A, help="half inter-leg angle"
    )
    parser.add_argument(
        "--T", type=cli.positive_float, default=G.DEFAULT_GAIT_T, help="step duration [s]"
    )
    parser.add_argument("--degree", type=cli.positive_int, default=1, help="degree of w_ref (≥ 1)")
    cli.add_out_argument(parser)
    args = parser.parse_args(argv)
    walker = _walker(args.walker)
    out = cli.out_dir(args.out, overwrite=args.overwrite)
    try:
        return GS.write(out, walker, args.a, args.T, args.degree, args.quick)
    except SolverError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    cli.run(main)
