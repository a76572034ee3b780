"""Table 1 of the paper: the LMI designs, their certificates, and Figs. 3, 4, 11.

    python -m experiments.table1 [--params FILE] [--n-samples N] [--polish] [--no-figures] --out DIR

Writes DIR/table1.json, DIR/table1.md and DIR/fig3_box.png, DIR/fig4_prism.png,
DIR/fig11_hull.png (μ(t) inside the box, the prism and the hull). docs/method.md §5, §6, §8.
The designs are the rows of ``jaxacro.designs``: the paper's five, the paper's hand-sized prism
(prism-paper, h2-prism-paper; certified on the prism and on the hull) and the deterministic
minimum-norm variants.
"""

from __future__ import annotations

import argparse
import sys

from experiments.common import cli
from experiments.common import table1 as T1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.table1", description=__doc__.split("\n")[0]
    )
    cli.add_params_argument(ap)
    ap.add_argument(
        "--n-samples", type=cli.positive_int, default=279, help="samples of μ(t) (default 279)"
    )
    cli.add_out_argument(ap)
    ap.add_argument(
        "--polish",
        action="store_true",
        help="also polish the H2 optima (barrier Newton) and report CLARABEL's accuracy (slow)",
    )
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    try:
        params = cli.load_params(args.params)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    if args.n_samples < 4:
        raise ValueError(f"--n-samples must be at least 4, got {args.n_samples}")
    out = cli.out_dir(args.out, params, overwrite=args.overwrite)
    table, _ = T1.write(out, params, args.n_samples, args.polish, not args.no_figures)
    print(f"{'design':<15}{'‖K‖':>12}{'vertices':>10}{'certified':>11}{'margin':>11}{'solve s':>9}")
    for group in ("designs", "designs_min_norm"):
        for name, d in table[group].items():
            nrm = float("nan") if d["norm"] is None else d["norm"]
            m = float("nan") if d["margin"] is None else d["margin"]
            print(
                f"{name:<15}{nrm:>12.6g}{d['n_vertices']:>10}{str(d['certified']):>11}"
                f"{m:>11.3g}{d['solve_s']:>9.2f}"
            )
    h = table["hull"]
    print(f"hull: {h['n_samples']} samples, {h['n_vertices']} vertices, {h['n_facets']} facets")
    print(f"wrote {out / 'table1.json'}, {out / 'table1.md'}")
    return 0


if __name__ == "__main__":
    cli.run(main)
