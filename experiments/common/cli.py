"""Shared command-line plumbing of the experiments: one-line errors, argument types, results
folders that cannot lie.

Errors. :func:`run` is every script's entry point. Whatever goes wrong ends in ONE line on
stderr, ``error: <what> ...``, naming the option or file, and an exit status:

    2    bad input or environment: the package's errors (``JaxacroError``: bad parameters, an
         infeasible LMI, a reference step that cannot be built), ``ValueError``, ``OSError``
         (unreadable ``--params``, an ``--out`` that cannot be written), ``OverflowError``,
         argparse's own errors (unknown option, bad value, missing ``--out``);
    1    an internal error (a bug): the exception in one line; ``--debug`` shows the traceback;
    130  Ctrl-C (KeyboardInterrupt);   143  SIGTERM.

Results folders. :func:`out_dir` checks ``--out`` up front (a file, a parent that is a file, an
unwritable parent) and keeps a manifest ``DIR/run.json``: the run record of every run that wrote
into the folder (command, argv, params, jaxacro version, start/finish time, status) and, for
every file written through this module, the run it came from, its size and SHA-256. A folder
holds the results of one configuration (command, parameters by value, options): a run of another
one is refused unless ``--overwrite``, which deletes the files of the manifest first (the
results are replaced completely; files the manifest does not list are left alone); a rerun of
the same configuration replaces files one by one. The summary ``README.md`` is
deleted when a run writes its first file and written last, listing only files of the same run
(:func:`produced`). Every file is written atomically (a temporary file in the same folder, then
``os.replace``): a run that stops leaves complete files or none, and the manifest says which run
made each. A folder that holds files of a run that has not completed (still running, killed,
interrupted or failed after writing) carries a marker file ``INCOMPLETE``, written before the
run's first file (or before ``--overwrite`` deletes anything) and removed only when the run
completes: a run stopped at any moment, even by SIGKILL, leaves its folder as it was or visibly
incomplete. The next run of the same configuration says so, replaces the partial files and, when
it completes, deletes those it did not rewrite (never new results beside stale ones); the old
summary ``README.md`` goes with the run's first file. JSON is strict (:func:`write_json`): no
NaN/Infinity tokens (a non-finite value is ``null``, its place and value listed under
``nonfinite_values``), and every JSON object records the run it came from under ``run``. A
folder created by a run that fails before writing any result is removed again.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import hashlib
import json
import math
import os
import re
import signal
import sys
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

import jaxacro
from jaxacro import distributed as dist
from jaxacro.errors import InputError, JaxacroError
from jaxacro.model import DEFAULT_PARAMS, Params

EXIT_INPUT = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
MANIFEST = "run.json"
INCOMPLETE = "INCOMPLETE"  # present while the folder holds files of a run that did not complete
SUMMARIES = ("README.md",)  # written last by the main job; deleted with a run's first file
MANIFEST_FORMAT = "jaxacro-results/1"
MAX_PARAMS_BYTES = 1 << 20
MAX_INT = 2**31 - 1  # integer options (counts, seeds) above this are not meant


class Terminated(BaseException):
    """SIGTERM, raised in the main thread by :func:`run`'s signal handler."""


# --------------------------------------------------------------------------------------------
# argument types (argparse ``type=``): the message appears as "argument --opt: <message>"


def _number(text: str, kind: type) -> float | int:
    s = str(text).strip()
    try:
        v = kind(s)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    if kind is int and abs(v) > MAX_INT:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_INT}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An integer ≥ 1."""
    v = _number(text, int)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return v


def nonnegative_int(text: str) -> int:
    """An integer ≥ 0."""
    v = _number(text, int)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """A finite float (no nan, inf)."""
    return _number(text, float)


def positive_float(text: str) -> float:
    """A finite float > 0."""
    v = _number(text, float)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def nonnegative_float(text: str) -> float:
    """A finite float ≥ 0."""
    v = _number(text, float)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text!r}")
    return v


def umax(text: str) -> float | None:
    """A saturation level: a positive finite number [Nm], or 'none' (unsaturated)."""
    if str(text).strip().lower() == "none":
        return None
    try:
        return positive_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"must be a positive number [Nm] or 'none', got {text!r}"
        ) from None


def check_delta(delta, option: str = "--delta") -> tuple[float, float]:
    """Relative velocity errors (δ1, δ2): finite, > −1 (dq keeps its sign), not both zero.

    δ = (0, 0) starts on the reference: the error ratio ‖x(T) − x_ref(T)‖ / ‖x(0) − x_ref(0)‖
    is undefined. InputError names ``option`` otherwise.
    """
    try:
        d = tuple(float(v) for v in delta)
    except (TypeError, ValueError):
        raise InputError(f"{option} must be two numbers D1 D2, got {delta!r}") from None
    if len(d) != 2:
        raise InputError(f"{option} must be two numbers D1 D2, got {len(d)}")
    if not all(math.isfinite(v) for v in d):
        raise InputError(f"{option} must be finite, got {d}")
    if min(d) <= -1:
        raise InputError(f"{option} must be > -1 (dq(0) = dq_ref(0)·(1 + δ)), got {d}")
    if d == (0.0, 0.0):
        raise InputError(f"{option} 0 0 gives no initial error (the error ratio is undefined)")
    return d


def parser(
    command: str, doc: str | None, quick: str | None = None, params: bool = False
) -> argparse.ArgumentParser:
    """The parser of ``python -m COMMAND``: the module docstring ``doc`` as its description
    (verbatim), then the flags the scripts share, in this order: ``--quick`` (with ``quick`` as
    its help) where ``quick`` is given, ``--params FILE`` where ``params``."""
    ap = argparse.ArgumentParser(
        prog=f"python -m {command}",
        description=doc,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    if quick is not None:
        ap.add_argument("--quick", action="store_true", help=quick)
    if params:
        add_params_argument(ap)
    return ap


def add_delta_argument(parser: argparse.ArgumentParser, default=(0.2, 0.2)) -> None:
    """--delta D1 D2 (finite floats; check the pair with :func:`check_delta` after parsing)."""
    parser.add_argument(
        "--delta",
        nargs=2,
        type=finite_float,
        default=list(default),
        metavar=("D1", "D2"),
        help=f"relative velocity errors, dq(0) = dq_ref(0)·(1 + δ) (default {default[0]:g} "
        f"{default[1]:g})",
    )


# --------------------------------------------------------------------------------------------
# parameters


def add_params_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="JSON object with m1, m2, l1, l2, I1, I2 (and optional g); "
        "default: the parameters of docs/method.md §10",
    )


def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise InputError(f"duplicate key {k!r}")
        d[k] = v
    return d


def _no_constant(token: str):
    raise InputError(f"{token} is not a number")


def load_params(path: str | Path | None, option: str = "--params") -> Params:
    """The parameters of ``--params FILE``, or the defaults; InputError names the file and why.

    The file: at most 1 MiB of UTF-8 JSON, one object, no duplicate keys, no NaN/Infinity
    tokens, values real numbers (``Params.from_dict``, then ``Params``' own validation).
    """
    if path is None:
        _RUN.params = DEFAULT_PARAMS
        return DEFAULT_PARAMS
    where = f"{option} {path}"
    p = Path(path)
    if str(path).strip() == "":
        raise InputError(f"{option} must name a file, got {str(path)!r}")
    try:
        if p.is_dir():
            raise InputError(f"{where} is a folder, not a parameter file")
        if not p.exists():
            raise InputError(f"{where}: parameter file not found")
        if p.stat().st_size > MAX_PARAMS_BYTES:
            raise InputError(f"{where} is too large for a parameter file")
        raw = p.read_bytes()
    except OSError as err:
        raise InputError(f"{where}: cannot read it ({err.strerror or err})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{where} is not UTF-8 text") from None
    try:
        d = json.loads(text, object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except json.JSONDecodeError as err:
        raise InputError(f"{where} is not valid JSON: {err}") from None
    except InputError as err:
        raise InputError(f"{where}: {err}") from None
    except RecursionError:
        raise InputError(f"{where} is nested too deeply") from None
    if not isinstance(d, dict):
        raise InputError(f"{where} must hold a JSON object, got {type(d).__name__}")
    try:
        _RUN.params = Params.from_dict(d)
    except (ValueError, OverflowError) as err:
        raise InputError(f"{where}: {err}") from None
    return _RUN.params


# --------------------------------------------------------------------------------------------
# strict JSON


def to_jsonable(obj, _path: str = "", _bad: dict | None = None):
    """numpy/jax arrays and scalars → lists and numbers, recursively; non-finite → None.

    With ``_bad`` (a dict) the JSON pointer of every non-finite value is recorded there.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, f"{_path}/{k}", _bad) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, f"{_path}/{i}", _bad) for i, v in enumerate(obj)]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "__array__") or isinstance(obj, (int, float, np.generic)):
        arr = np.asarray(obj)
        if arr.ndim:
            return [to_jsonable(v, f"{_path}/{i}", _bad) for i, v in enumerate(arr)]
        v = arr.item()
        if isinstance(v, float) and not math.isfinite(v):
            if _bad is not None:
                _bad[_path or "/"] = repr(v)  # 'nan', 'inf', '-inf'
            return None
        return v
    raise TypeError(f"cannot write {type(obj).__name__} to JSON (at {_path or '/'})")


def checksum(obj) -> str:
    """SHA-256 of the canonical JSON of ``obj`` (sorted keys, no whitespace)."""
    text = json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def dumps(obj, record: dict | None = None) -> str:
    """Strict JSON text of obj: non-finite values → null, listed under ``nonfinite_values``."""
    bad: dict = {}
    payload = to_jsonable(obj, "", bad)
    if isinstance(payload, dict):
        if record is not None and "run" not in payload:
            payload["run"] = record
        if bad:
            payload["nonfinite_values"] = bad  # JSON pointer → the value written as null
    return json.dumps(payload, indent=1, allow_nan=False) + "\n"


# --------------------------------------------------------------------------------------------
# the run, its record and its results folders


@dataclasses.dataclass
class _Run:
    command: str | None = None
    argv: list | None = None
    started: str = ""
    run_id: str = ""
    params: Params | None = None  # the last parameters load_params returned
    stop: int = 0  # the signal (SIGINT, SIGTERM) that asked this run to stop


_RUN = _Run()
_FOLDERS: dict[Path, _Folder] = {}


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _caller_command() -> str:
    """The module (as run with -m) of the nearest caller outside this module."""
    f = sys._getframe(1)
    while f is not None and f.f_globals.get("__name__") == __name__:
        f = f.f_back
    if f is None:
        return "python"
    spec = f.f_globals.get("__spec__")
    return getattr(spec, "name", None) or f.f_globals.get("__name__") or "python"


def _run_id() -> str:
    if not _RUN.run_id:
        _RUN.run_id = f"{datetime.datetime.now(datetime.UTC):%Y%m%dT%H%M%SZ}-{os.getpid()}"
        _RUN.started = _now()
    return _RUN.run_id


def run_record(params: Params | dict | None = None, command: str | None = None) -> dict:
    """The record of this run: command, argv, params, jaxacro version, start time, run id."""
    if isinstance(params, Params):
        params = params.to_dict()
    rid = _run_id()
    return {
        "command": command or _RUN.command or _caller_command(),
        "argv": None if _RUN.argv is None else list(_RUN.argv),  # None: called as a function
        "params": params,
        "jaxacro_version": jaxacro.__version__,
        "time": _RUN.started,
        "run_id": rid,
    }


@dataclasses.dataclass
class _Folder:
    path: Path
    record: dict
    created: list  # folders this run created (deepest last)
    manifest: dict
    stale: list = dataclasses.field(default_factory=list)  # summaries to delete at first write
    writing: bool = False  # this run has begun to change the folder (INCOMPLETE is there)


def _empty_manifest() -> dict:
    return {"format": MANIFEST_FORMAT, "runs": {}, "files": {}}


def _read_manifest(out: Path, option: str) -> dict | None:
    f = out / MANIFEST
    if not f.exists():
        return None
    try:
        m = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        m = None
    if (
        not isinstance(m, dict)
        or m.get("format") != MANIFEST_FORMAT
        or not isinstance(m.get("runs"), dict)
        or not isinstance(m.get("files"), dict)
    ):
        raise InputError(
            f"{option} {out} holds an unreadable {MANIFEST}; pass --overwrite to start afresh "
            "or choose another folder"
        )
    return m


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError, TypeError):
        return False
    return True


def _options(argv) -> list | None:
    """argv without the options that do not change the results (--out, --overwrite, --debug)
    and without --params FILE (the parameters are compared by value)."""
    if argv is None:
        return None
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--out", "--params"):
            skip = True
        elif a in ("--overwrite", "--debug") or a.startswith(("--out=", "--params=")):
            pass
        else:
            out.append(a)
    return out


def _config(rec: dict) -> tuple:
    """What makes two runs' results interchangeable: command, parameters, options."""
    params = json.dumps(rec.get("params"), sort_keys=True)
    return rec.get("command"), params, json.dumps(_options(rec.get("argv")))


def check_out(path, option: str = "--out") -> Path:
    """The output folder, checked without creating anything; InputError names the problem."""
    if path is None or str(path).strip() == "":
        raise InputError(f"{option} must name a folder, got {str(path)!r}")
    out = Path(path)
    try:
        if out.exists() and not out.is_dir():
            raise InputError(f"{option} {path} exists and is not a folder")
        p = out
        while not p.exists() and not p.is_symlink():
            p = p.parent
        if not p.is_dir():
            raise InputError(f"{option} {path} cannot be created: {p} is not a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(f"{option} {path}: {p} is not writable")
    except OSError as err:
        raise InputError(f"{option} {path}: {err.strerror or err}") from None
    return out


def add_out_argument(parser: argparse.ArgumentParser, required: bool = True) -> None:
    """--out DIR, --overwrite (replace another run's results) and --debug (tracebacks)."""
    parser.add_argument("--out", required=required, metavar="DIR", help="output folder")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the results of another run (other command or parameters) in --out",
    )
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an internal error"
    )


def out_dir(
    path,
    params: Params | None = None,
    *,
    overwrite: bool = False,
    option: str = "--out",
    command: str | None = None,
) -> Path:
    """Checks, claims and creates the results folder ``path``; returns it as a Path.

    Refuses (InputError) a folder that holds results of another command or other parameters
    unless ``overwrite`` (then the files its manifest lists are deleted first, the folder marked
    ``INCOMPLETE`` meanwhile), and a folder another live process is writing into. The old summary
    README is deleted when this run writes its first file (:func:`_begin_writing`). A folder
    left ``INCOMPLETE`` by an earlier run of the same configuration is taken over with a note on
    stderr. A folder already claimed by this process (a job running its sub-experiments into one
    folder) is joined.
    """
    out = check_out(path, option)
    if dist.is_secondary():
        return out  # a sweep over several processes: process 0 claims and writes the folder
    key = out.resolve()
    if key in _FOLDERS:
        return out
    record = run_record(params if params is not None else _RUN.params, command)
    manifest = _read_manifest(out, option) if not overwrite else None
    stale: list = []
    if overwrite:
        with contextlib.suppress(InputError):
            manifest = _read_manifest(out, option)
        if manifest is not None:
            _refuse_live_writer(manifest, out, option)
            if manifest["files"]:
                _write_marker(out, record, "deleting the results of the earlier runs")
            for name in manifest["files"]:
                with contextlib.suppress(FileNotFoundError):
                    (out / name).unlink()
        with contextlib.suppress(FileNotFoundError):
            (out / MANIFEST).unlink()
        manifest = None
    if manifest is not None:
        owners = {e.get("run") for e in manifest["files"].values() if isinstance(e, dict)}
        _refuse_live_writer(manifest, out, option)
        for rid, rec in manifest["runs"].items():
            if not isinstance(rec, dict):
                continue
            mine = _config(record)
            theirs = _config(rec)
            if rid in owners and theirs != mine:
                opts = " ".join(_options(rec.get("argv")) or []) or "(none)"
                what = (
                    ""
                    if theirs[0] != mine[0]
                    else " with other parameters"
                    if theirs[1] != mine[1]
                    else f" with other options: {opts}"
                )
                done = "" if rec.get("status") == "complete" else ", did not complete"
                raise InputError(
                    f"{option} {out} holds results of another run ({rec.get('command')}{what}, "
                    f"{rec.get('time')}{done}); pass --overwrite to replace them or choose another "
                    "folder"
                )
        for rid in [r for r in manifest["runs"] if r not in owners]:
            del manifest["runs"][rid]  # runs whose files were all replaced since
        stale = [n for n in SUMMARIES if n in manifest["files"]]
        if (out / INCOMPLETE).exists():
            print(
                f"note: {out} was left incomplete by an earlier run (see {out / INCOMPLETE}); "
                "this run replaces its files",
                file=sys.stderr,
                flush=True,
            )
    elif (out / "README.md").is_file() and _is_summary(out / "README.md"):
        stale = ["README.md"]  # a summary from before manifests: it may describe anything
    p = out
    missing = []
    while not p.exists():
        missing.append(p)
        p = p.parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{option} {out} cannot be created: {err.strerror or err}") from None
    created = list(reversed(missing))
    _remove_dead_temporaries(out)
    manifest = manifest or _empty_manifest()
    manifest["runs"][record["run_id"]] = record | {"pid": os.getpid(), "status": "running"}
    folder = _Folder(out, record, created, manifest, stale)
    _FOLDERS[key] = folder
    _write_manifest(folder)
    return out


def _refuse_live_writer(manifest: dict, out: Path, option: str) -> None:
    """InputError if another live process is writing into ``out`` (its record says running)."""
    for rec in manifest["runs"].values():
        if isinstance(rec, dict) and rec.get("status") == "running":
            if rec.get("pid") != os.getpid() and _pid_alive(rec.get("pid")):
                raise InputError(
                    f"{option} {out}: another run (pid {rec.get('pid')}, "
                    f"{rec.get('command')}) is writing into it"
                )


_TMP_NAME = re.compile(r"^\..+\.tmp(\d+)")  # the temporaries of atomic() and write_text()


def _remove_dead_temporaries(out: Path) -> None:
    """Temporary files left in ``out`` by killed processes (their pid is not alive) go."""
    for f in out.iterdir():
        m = _TMP_NAME.match(f.name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(m.group(1)):
            with contextlib.suppress(OSError):
                f.unlink()


def _write_marker(out: Path, record: dict, doing: str) -> None:
    """DIR/INCOMPLETE: which run is changing the folder (written before it changes anything)."""
    text = (
        f"This folder is incomplete: run {record['run_id']} ({record['command']}, started "
        f"{record['time']}, pid {os.getpid()}) is {doing} and has not completed.\n"
        f"If that process is gone, the run was stopped: the files {MANIFEST} lists under its run "
        "id are partial results. Run the same command again to complete them (or another one "
        "with --overwrite to replace them). This file goes when a run completes.\n"
    )
    _atomic_write_bytes(out / INCOMPLETE, text.encode())


def _begin_writing(path: Path) -> None:
    """Before this run's first file in a folder: the INCOMPLETE marker, then the old summary
    README goes (a summary never sits beside results it does not describe)."""
    folder = _folder_of(path)
    if folder is None or folder.writing or path.name in (MANIFEST, INCOMPLETE):
        return
    _write_marker(folder.path, folder.record, "writing its results")
    folder.writing = True
    for name in folder.stale:
        with contextlib.suppress(FileNotFoundError):
            (folder.path / name).unlink()
        folder.manifest["files"].pop(name, None)
    folder.stale = []
    _write_manifest(folder)


def _partial(manifest: dict) -> list[str]:
    """The files the manifest lists whose run has not completed (running, stopped, failed)."""
    runs = manifest["runs"]
    return [
        n
        for n, e in manifest["files"].items()
        if not isinstance(e, dict) or (runs.get(e.get("run")) or {}).get("status") != "complete"
    ]


def _settle_marker(folder: _Folder) -> None:
    """INCOMPLETE stays exactly while the manifest lists a file of a run that did not complete."""
    if _partial(folder.manifest):
        if not (folder.path / INCOMPLETE).exists():
            _write_marker(folder.path, folder.record, "stopped")
    else:
        with contextlib.suppress(FileNotFoundError):
            (folder.path / INCOMPLETE).unlink()


def note_run(out, **fields) -> None:
    """Adds ``fields`` (JSON values, e.g. ``stages``, ``total_s``) to this run's record in
    DIR/run.json; nothing if this process has not claimed ``out``."""
    folder = _FOLDERS.get(Path(out).resolve())
    if folder is None:
        return
    folder.manifest["runs"][folder.record["run_id"]].update(to_jsonable(fields))
    _write_manifest(folder)


def _is_summary(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.readline().startswith("# jaxacro")
    except OSError:
        return False


def _write_manifest(folder: _Folder) -> None:
    _atomic_write_bytes(
        folder.path / MANIFEST, (json.dumps(folder.manifest, indent=1) + "\n").encode()
    )


def _folder_of(path: Path) -> _Folder | None:
    return _FOLDERS.get(Path(path).parent.resolve())


def produced(out) -> list[str]:
    """Names of the files this run wrote into the folder ``out`` (through this module)."""
    folder = _FOLDERS.get(Path(out).resolve())
    if folder is None:
        return []
    rid = folder.record["run_id"]
    return sorted(n for n, e in folder.manifest["files"].items() if e.get("run") == rid)


def _register(path: Path) -> None:
    folder = _folder_of(path)
    if folder is None or path.name == MANIFEST:
        return
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    folder.manifest["files"][path.name] = {
        "run": folder.record["run_id"],
        "bytes": path.stat().st_size,
        "sha256": h.hexdigest(),
    }
    _write_manifest(folder)


# --------------------------------------------------------------------------------------------
# atomic writes


@contextlib.contextmanager
def atomic(path) -> Iterator[Path]:
    """A temporary path in the same folder (same suffix); renamed onto ``path`` on success.

    On an exception (or Ctrl-C) the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _begin_writing(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    _register(path)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_text(path, text: str) -> Path:
    """Writes text atomically (and records the file in its folder's manifest)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _begin_writing(path)
    _atomic_write_bytes(path, text.encode("utf-8"))
    _register(path)
    return path


def write_json(path, obj, params: Params | None = None) -> Path:
    """Strict JSON (:func:`dumps`), atomically; a JSON object gets the ``run`` record."""
    path = Path(path)
    folder = _folder_of(path)
    record = folder.record if folder is not None and params is None else run_record(params)
    return write_text(path, dumps(obj, record))


def write_cache(path, params: Params, key: str, payload) -> Path:
    """A cached intermediate result: {"params", key: payload, "sha256"} (strict JSON, atomic).

    The checksum covers the parameters and the payload (:func:`checksum`), so that a truncated,
    edited or foreign file is recognised by :func:`read_cache`.
    """
    body = {"params": params.to_dict(), key: payload}
    return write_json(path, body | {"sha256": checksum(body)}, params)


def read_cache(
    path, params: Params, key: str, check: Callable[[object], str | None] | None = None
) -> tuple[object | None, str]:
    """(payload, "") of a :func:`write_cache` file that is intact and for ``params``, else
    (None, why): absent, unreadable, not JSON, other parameters, a checksum mismatch, or the
    reason ``check(payload)`` gives (e.g. wrong shapes)."""
    path = Path(path)
    if not path.exists():
        return None, "absent"
    try:
        rec = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, InputError, RecursionError) as e:
        return None, f"unreadable ({' '.join(str(e).split())})"
    if not isinstance(rec, dict) or key not in rec or "params" not in rec:
        return None, f"not a cache of {key}"
    if rec["params"] != params.to_dict():
        return None, "computed for other parameters"
    try:
        ok = rec.get("sha256") == checksum({"params": rec["params"], key: rec[key]})
    except (TypeError, ValueError):
        ok = False
    if not ok:
        return None, "checksum mismatch (edited or truncated)"
    why = check(rec[key]) if check is not None else None
    if why:
        return None, why
    return rec[key], ""


def save_figure(fig, path, **kwargs) -> Path:
    """``fig.savefig`` atomically."""
    with atomic(path) as tmp:
        fig.savefig(tmp, **kwargs)
    return Path(path)


def _finish(status: str, message: str | None) -> list[str]:
    """Marks this run's record in every folder it opened; removes folders it left empty.

    A complete run deletes the files left by earlier runs of its configuration that did not
    complete and that it did not rewrite; INCOMPLETE goes when no listed file is of such a run
    (:func:`_settle_marker`). Returns notes for the error line (where partial results were left).
    """
    notes = []
    for key, folder in list(_FOLDERS.items()):
        rid = folder.record["run_id"]
        files, runs = folder.manifest["files"], folder.manifest["runs"]
        mine = [n for n, e in files.items() if e.get("run") == rid]
        if status != "complete" and not mine:
            del runs[rid]
            if files or runs:
                _write_manifest(folder)
            else:
                with contextlib.suppress(FileNotFoundError):
                    (folder.path / MANIFEST).unlink()
            _settle_marker(folder)
            for d in reversed(folder.created):
                with contextlib.suppress(OSError):
                    d.rmdir()  # only if empty
        else:
            entry = runs[rid]
            entry.update(status=status, finished=_now())
            if message:
                entry["error"] = message
            if status == "complete":
                for name in _partial(folder.manifest):  # this run's own are complete now
                    with contextlib.suppress(FileNotFoundError):
                        (folder.path / name).unlink()
                    del files[name]
                owners = {e.get("run") for e in files.values()}
                for r in [r for r in runs if r not in owners and r != rid]:
                    del runs[r]
            _write_manifest(folder)
            _settle_marker(folder)
            if status != "complete":
                notes.append(f"partial results of this run in {folder.path} (see {INCOMPLETE})")
        del _FOLDERS[key]
    return notes


# --------------------------------------------------------------------------------------------
# the entry point


class _ArgparseError(InputError):
    pass


def _argparse_error(self, message):
    raise _ArgparseError(f"{message} (see {self.prog} --help)")


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and getattr(err, "filename", None):
        text = f"{err.strerror or err}: {err.filename}"
    else:
        text = str(err) or type(err).__name__
    if isinstance(err, (MemoryError,)):
        text = f"out of memory {text}".strip()
    return " ".join(text.split())


_RETRY_S = 0.5


def _stop_exception(signum) -> BaseException:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated()


def _on_signal(signum, frame):
    # An exception raised here can be swallowed (a signal landing in a gc callback or __del__
    # only prints "Exception ignored"); SIGALRM raises it again until it lands.
    _RUN.stop = signum
    signal.setitimer(signal.ITIMER_REAL, _RETRY_S)
    raise _stop_exception(signum)


def _unraisable(hook):
    def quiet(u):  # a stop request swallowed in a callback: SIGALRM raises it again
        if not isinstance(u.exc_value, (KeyboardInterrupt, Terminated)):
            hook(u)

    return quiet


def _on_alarm(signum, frame):
    if _RUN.stop:
        signal.setitimer(signal.ITIMER_REAL, _RETRY_S)
        raise _stop_exception(_RUN.stop)


def run(main: Callable[[list[str] | None], object], argv: list[str] | None = None) -> None:
    """Runs ``main(argv)`` as a command; every failure ends in one line and an exit status.

    See the module docstring for the exit statuses. ``--debug`` (anywhere in argv; removed
    before ``main`` sees it) prints the traceback as well.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    mod = main.__module__
    _RUN.command = getattr(spec, "name", None) if mod == "__main__" else mod
    _RUN.argv = argv
    _RUN.stop = 0
    handlers = {signal.SIGINT: _on_signal, signal.SIGTERM: _on_signal, signal.SIGALRM: _on_alarm}
    try:
        old_handlers = {s: signal.signal(s, h) for s, h in handlers.items()}
    except ValueError:  # not the main thread
        old_handlers = {}
    old_error, old_hook = argparse.ArgumentParser.error, sys.unraisablehook
    argparse.ArgumentParser.error = _argparse_error
    sys.unraisablehook = _unraisable(old_hook)
    code, status, msg = 0, "complete", None
    try:
        main(argv)
        if _RUN.stop:  # the signal's exception was swallowed and main ran to its end
            raise _stop_exception(_RUN.stop)
    except SystemExit as err:
        if isinstance(err.code, str):
            code, status, msg = EXIT_INPUT, "failed", err.code.removeprefix("error: ")
        else:
            code = 0 if err.code is None else int(err.code)
            status = "complete" if code == 0 else "failed"
    except KeyboardInterrupt:
        signal.setitimer(signal.ITIMER_REAL, 0)
        code, status, msg = EXIT_INTERRUPTED, "interrupted", "interrupted (Ctrl-C)"
    except Terminated:
        signal.setitimer(signal.ITIMER_REAL, 0)
        code, status, msg = EXIT_TERMINATED, "terminated", "terminated (SIGTERM)"
    except (JaxacroError, ValueError, OverflowError, OSError, MemoryError) as err:
        code, status, msg = EXIT_INPUT, "failed", _one_line(err)
        if debug:
            traceback.print_exc()
    except Exception as err:  # a bug: say so, in one line
        code, status = EXIT_INTERNAL, "failed"
        msg = f"internal error: {type(err).__name__}: {_one_line(err)}"
        if debug:
            traceback.print_exc()
        else:
            msg += " (rerun with --debug for the traceback)"
    finally:
        argparse.ArgumentParser.error, sys.unraisablehook = old_error, old_hook
        if old_handlers:
            signal.setitimer(signal.ITIMER_REAL, 0)
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
    try:
        notes = _finish(status, msg)
    except (OSError, KeyboardInterrupt, Terminated):
        notes = []
    if msg:
        print("error: " + "; ".join([msg, *notes]), file=sys.stderr, flush=True)
    sys.exit(code)
