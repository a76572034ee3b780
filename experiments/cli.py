"""Shared command-line plumbing for the experiments: parameters, output folder, clean errors."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxacro.model import DEFAULT_PARAMS, Params


def add_params_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="JSON object with m1, m2, l1, l2, I1, I2 (and optional g); "
        "default: SPEC §10 parameters",
    )


def load_params(path: str | None) -> Params:
    """The parameters of --params FILE, or the defaults; ValueError names the problem."""
    return DEFAULT_PARAMS if path is None else Params.from_json(path)


def out_dir(path: str) -> Path:
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def to_jsonable(obj):
    """numpy/jax arrays and scalars → lists and floats, recursively."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    return obj


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(to_jsonable(obj), indent=1))


def run(main: Callable[[list[str] | None], object], argv: list[str] | None = None) -> None:
    """Runs ``main``; a ValueError (bad input) becomes one line on stderr and exit status 2."""
    try:
        main(argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
