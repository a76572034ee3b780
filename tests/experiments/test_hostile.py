"""Hostile input against every command: one line on stderr, the right exit status, and a results
folder that does not lie (experiments.common.cli).

The commands run as subprocesses. Starting Python with jax costs seconds, so the bulk of the
cases run in ONE subprocess (``_DRIVER``: each case is ``cli.run(module.main, argv)`` in its own
folder, stderr captured); a few run alone (``python -m``: the entry point itself, Ctrl-C,
SIGTERM, internal errors). Every case fails during validation, before any long work.
"""

import ast
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.common import cli
from jaxacro.errors import InputError
from jaxacro.model import DEFAULT_PARAMS, Params
from tests.support.run_cli import run_command
from tests.support.table1_gains import GAINS

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
COMMANDS = (
    "reference",
    "table1",
    "simulate",
    "saturation",
    "figures",
    "montecarlo",
    "refine",
    "reproduce",
    "bench_lmi",
    "benchmark",
    "certify_saturation",
    "gait",
    "walk",
    "robustness",
    "certify_walking",
)
# these take no --params
NO_PARAMS = ("bench_lmi", "benchmark", "gait", "walk", "robustness", "certify_walking")
GOOD = DEFAULT_PARAMS.to_dict()
BASE = {"simulate": ["--design", "box"]}  # required options other than --out

# The driver: runs the cases of cases.json, each in its own folder, and writes results.json.
_DRIVER = textwrap.dedent(
    """
    import contextlib, importlib, io, json, os, sys
    from experiments.common import cli
    cases = json.load(open("cases.json"))
    results = {}
    for cid, (module, argv) in cases.items():
        os.makedirs(cid, exist_ok=True)
        os.chdir(cid)
        cli._RUN = cli._Run()
        err = io.StringIO()
        code = None
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                cli.run(importlib.import_module("experiments." + module).main, argv)
            except SystemExit as e:
                code = e.code
        os.chdir("..")
        results[cid] = {"code": code, "stderr": err.getvalue()}
    json.dump(results, open("results.json", "w"))
    """
)

P_FIELDS = ("m1", "m2", "l1", "l2", "I1", "I2")


def _params_cases() -> dict:
    """--params files of every class → (file content as bytes, words the message must hold)."""
    good = json.dumps(GOOD)
    return {
        "p_not_json": (b"{m1: 1", ["not valid JSON"]),
        "p_not_utf8": (b'{"m1": "\xff\xfe"}', ["UTF-8"]),
        "p_array": (b"[1, 2, 3]", ["JSON object"]),
        "p_empty": (b"", ["not valid JSON"]),
        "p_duplicate": (good[:-1].encode() + b', "m1": 3.0}', ["duplicate key", "m1"]),
        "p_nan_token": (good.replace("4.777967", "NaN").encode(), ["NaN"]),
        "p_infinity_token": (good.replace("4.777967", "Infinity").encode(), ["Infinity"]),
        "p_bool": (json.dumps({**GOOD, "l1": True}).encode(), ["l1", "number"]),
        "p_null": (json.dumps({**GOOD, "I1": None}).encode(), ["I1", "number"]),
        "p_string": (json.dumps({**GOOD, "m2": "1.7"}).encode(), ["m2", "number"]),
        "p_list": (json.dumps({**GOOD, "m2": [1.7]}).encode(), ["m2", "number"]),
        "p_negative": (json.dumps({**GOOD, "I1": -0.3}).encode(), ["I1", "positive"]),
        "p_zero": (json.dumps({**GOOD, "g": 0}).encode(), ["g", "positive"]),
        "p_tiny": (json.dumps({**GOOD, "l1": 1e-300}).encode(), ["l1", "outside"]),
        "p_huge": (json.dumps({**GOOD, "l2": 1e300}).encode(), ["l2", "outside"]),
        "p_overflow": (good.replace("4.777967", "1e999").encode(), ["m1", "finite"]),
        "p_bigint": (good.replace("4.777967", "9" * 400).encode(), ["m1", "too large"]),
        "p_missing": (json.dumps({"m1": 1.0}).encode(), ["missing parameter"]),
        "p_unknown": (json.dumps({**GOOD, "m3": 1.0}).encode(), ["unknown parameter", "m3"]),
        "p_lemma": (json.dumps({**GOOD, "l1": 5.0, "I2": 1e-4}).encode(), ["θ2 > θ3"]),
    }


def _bad_options(*cases) -> list:
    """Bad options → [(argv, the word the message must hold)]: a case is "ARGV" (the message
    names its last option) or (ARGV, word); ARGV is a string of words or a list."""
    out = []
    for case in cases:
        argv, word = (case, None) if isinstance(case, str) else case
        argv = argv.split() if isinstance(argv, str) else argv
        out.append((argv, word or [a for a in argv if a.startswith("--")][-1]))
    return out


def _cases(tmp: Path) -> dict:
    """case id → (module, argv, exit status, words the one line must hold)."""
    c = {}
    pfile = {}
    for cid, (content, words) in _params_cases().items():
        f = tmp / "params" / f"{cid}.json"
        f.parent.mkdir(exist_ok=True)
        f.write_bytes(content)
        pfile[cid] = f
        # every params class through one command (one loader), a few through all commands
        c[cid] = ("reference", ["--params", str(f), "--out", "out"], 2, ["--params", *words])
    (tmp / "afile").write_text("not a folder")
    for cmd in COMMANDS:
        b = BASE.get(cmd, [])
        c[f"{cmd}_out_is_file"] = (
            cmd,
            [*b, "--out", str(tmp / "afile")],
            2,
            ["--out", "not a folder"],
        )
        c[f"{cmd}_out_under_file"] = (
            cmd,
            [*b, "--out", str(tmp / "afile" / "sub")],
            2,
            ["--out", "cannot be created"],
        )
        c[f"{cmd}_no_out"] = (cmd, b, 2, ["--out"])
        c[f"{cmd}_unknown_option"] = (cmd, [*b, "--bogus", "--out", "out"], 2, ["--bogus"])
        if cmd not in NO_PARAMS:
            c[f"{cmd}_params_dir"] = (
                cmd,
                [*b, "--params", str(tmp / "params"), "--out", "out"],
                2,
                ["--params", "folder"],
            )
            c[f"{cmd}_params_negative_mass"] = (
                cmd,
                [*b, "--params", str(pfile["p_negative"]), "--out", "out"],
                2,
                ["I1", "positive"],
            )
    c["reference_empty_out"] = ("reference", ["--out", ""], 2, ["--out"])
    c["reference_empty_params"] = ("reference", ["--params", "", "--out", "out"], 2, ["--params"])
    # options checked up front, named in the message
    box = "--design box"
    bad_opts = {
        "simulate": _bad_options(
            ("--design nope", "unknown design"),
            *(f"{box} {bad}" for bad in ("--delta nan 0.2", "--delta 0 0", "--delta -1 0.2")),
            *(f"{box} {bad}" for bad in ("--umax -3", "--umax inf")),
            *(f"{box} {bad}" for bad in ("--n-steps 2.5", "--n-steps 0")),
        ),
        "saturation": _bad_options(
            "--delta nan 0.2", "--delta 0 0", "--n-grid 0", ("--designs nope", "nope")
        ),
        "figures": _bad_options(
            "--frames 1", "--umax lots", "--delta inf 0", ("--design nope", "unknown design")
        ),
        "montecarlo": _bad_options(
            "--n 0",
            "--chunk 0",
            "--steps -4",
            "--mismatch nan",
            "--dq-span -0.1",
            "--umax -1",
            ("--designs nope", "nope"),
            "--mismatch 150",
            "--dq-span 1.5",
            "--n 1e3",
        ),
        "refine": _bad_options(
            "--train 0", "--heldout 0", "--heldout 2", "--steps -1", "--lr nan", "--u-max 0"
        ),
        "table1": _bad_options("--n-samples 3", "--n-samples x", "--n-samples " + "9" * 30),
        "reference": _bad_options("--T nan", "--n-samples 0"),
        "bench_lmi": _bad_options("--repeat 0", "--n-project -2"),
        "benchmark": _bad_options("--seed x"),
        "gait": _bad_options(
            (["--walker", str(tmp / "params")], "--walker"), "--degree 0", "--T -1"
        ),
        "certify_saturation": _bad_options(
            "--u-max 0", "--n-check 2", "--rate nan", ("--designs nope", "nope")
        ),
        "walk": _bad_options(
            "--steps 0",
            "--mc-n 0",
            "--mismatch -1",
            "--mismatch 50",
            "--processes 0",
            "--step-min -0.1",
            ("--design nope", "nope"),
        ),
        "robustness": _bad_options(
            "--seed -1",
            "--processes 0",
            "--criterion nope",
            "--tuned no-such-file.json",
            ("--design nope", "nope"),
        ),
        "certify_walking": _bad_options(
            "--u-max 0", "--u-max -1", "--seed -1", ("--design nope", "nope")
        ),
    }
    for cmd, cases in bad_opts.items():
        for i, (argv, word) in enumerate(cases):
            c[f"{cmd}_opt{i}"] = (cmd, [*argv, "--out", "out"], 2, [word])
    return c


@pytest.fixture(scope="module")
def driven(tmp_path_factory):
    """Runs every case of ``_cases`` in one subprocess; (cases, results, folder)."""
    tmp = tmp_path_factory.mktemp("hostile")
    cases = _cases(tmp)
    (tmp / "cases.json").write_text(json.dumps({k: v[:2] for k, v in cases.items()}))
    (tmp / "driver.py").write_text(_DRIVER)
    r = subprocess.run(
        [sys.executable, "driver.py"], cwd=tmp, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return cases, json.loads((tmp / "results.json").read_text()), tmp


def test_every_bad_input_ends_in_one_line_exit_2_and_leaves_nothing(driven):
    cases, results, tmp = driven
    bad = []
    for cid, (_, _, code, words) in cases.items():
        res = results[cid]
        lines = res["stderr"].strip().splitlines()
        ok = (
            res["code"] == code
            and len(lines) == 1
            and lines[0].startswith("error: ")
            and "Traceback" not in res["stderr"]
            and all(w in lines[0] for w in words)
            and not (tmp / cid / "out").exists()  # no folder left by an early error
        )
        if not ok:
            bad.append(f"{cid}: exit {res['code']}, stderr {res['stderr'][-300:]!r}")
    assert not bad, "\n".join(bad)
    assert (tmp / "afile").read_text() == "not a folder"  # --out FILE is never touched


def _run_module(module, *args, cwd, timeout=180, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", f"experiments.{module}", *args],
        cwd=cwd,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_every_command_is_listed():
    """COMMANDS (the hostile cases above run through every one) is every experiments/*.py that
    defines ``main``: a new command joins the list or this test fails."""
    with_main = {
        p.stem
        for p in (ROOT / "experiments").glob("*.py")
        if any(
            isinstance(n, ast.FunctionDef) and n.name == "main"
            for n in ast.parse(p.read_text()).body
        )
    }
    assert {"walk", "robustness", "reference"} <= with_main  # the scan sees the files
    assert sorted(COMMANDS) == sorted(with_main)


def test_entry_points_go_through_cli_run():
    """Every experiments/*.py script's ``__main__`` block is ``cli.run(main)``."""
    for name in COMMANDS:
        tree = ast.parse((ROOT / "experiments" / f"{name}.py").read_text())
        blocks = [
            [ast.unparse(b) for b in n.body]
            for n in tree.body
            if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)
        ]
        assert ["cli.run(main)"] in blocks, (name, blocks)


def _fake_run(folder: Path, command: str, params: dict, files: dict) -> dict:
    """A complete earlier run in ``folder``: its files and a manifest that lists them."""
    folder.mkdir(parents=True, exist_ok=True)
    rid = "20000101T000000Z-1"
    rec = {"command": command, "argv": [], "params": params, "jaxacro_version": "0.0"}
    man = {
        "format": cli.MANIFEST_FORMAT,
        "runs": {rid: rec | {"time": "2000", "run_id": rid, "pid": 1, "status": "complete"}},
        "files": {n: {"run": rid, "bytes": len(t), "sha256": ""} for n, t in files.items()},
    }
    for n, t in files.items():
        (folder / n).write_text(t)
    (folder / cli.MANIFEST).write_text(json.dumps(man))
    return man


def test_a_run_records_itself_and_stale_folders_are_refused_or_replaced(tmp_path):
    import hashlib

    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "mine.txt").write_text("a user's file")
    r = subprocess.run(
        [sys.executable, "-m", "experiments.reference", "--n-samples", "8", "--out", "res"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    man = json.loads((tmp_path / "res" / cli.MANIFEST).read_text())
    (rec,) = man["runs"].values()
    assert rec["status"] == "complete" and rec["params"] == GOOD
    assert rec["command"] == "experiments.reference" and rec["argv"][-1] == "res"
    assert sorted(man["files"]) == ["reference.json", "reference.png"]
    for name, e in man["files"].items():
        assert hashlib.sha256((tmp_path / "res" / name).read_bytes()).hexdigest() == e["sha256"]
    js = json.loads((tmp_path / "res" / "reference.json").read_text())
    assert js["run"]["params"] == GOOD and js["run"]["jaxacro_version"] and "mu_lo" in js
    old = {n: (tmp_path / "res" / n).read_bytes() for n in man["files"]}
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**GOOD, "g": 9.7}))
    # another command's results, and the same command with other parameters: refused, untouched
    # (in this process: tests/run_cli.py)
    res = str(tmp_path / "res")
    for cmd, argv, why in (
        ("table1", ["--out", res], "(experiments.reference,"),
        ("reference", ["--params", str(other), "--out", res], "parameters"),
        ("reference", ["--out", res], "options: --n-samples 8"),
    ):
        code, stderr = run_command(cmd, argv)
        lines = stderr.strip().splitlines()
        assert code == 2 and len(lines) == 1, stderr
        assert "holds results of another run" in lines[0] and "--overwrite" in lines[0]
        assert why in lines[0], lines[0]
        for n, t in old.items():
            assert (tmp_path / "res" / n).read_bytes() == t
    # --overwrite: the old run's files go first; this run fails (bad --a) after claiming the
    # folder, so nothing of either run is left, and the user's file is kept
    code, stderr = run_command("reference", ["--a", "3", "--out", res, "--overwrite"])
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in stderr, stderr
    left = sorted(p.name for p in (tmp_path / "res").iterdir())
    assert left == ["mine.txt"], left


def test_ctrl_c_and_sigterm_one_line_and_earlier_results_kept(tmp_path):
    # an earlier complete run with the same command and parameters: its files must survive
    old = {"reference.json": '{"old": 1}'}
    for sig, code, word in ((signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "SIGTERM")):
        folder = tmp_path / sig.name
        _fake_run(folder, "experiments.reference", GOOD, old)
        fresh = tmp_path / f"{sig.name}_fresh"
        procs = [_run_module("reference", "--out", str(d), cwd=tmp_path) for d in (folder, fresh)]
        t0 = time.time()
        for p, d in zip(procs, (folder, fresh), strict=True):
            # wait until the run has claimed its folder (its record is in the manifest)
            while time.time() - t0 < 120:
                m = d / cli.MANIFEST
                if m.exists() and len(json.loads(m.read_text() or "{}").get("runs", {})) >= (
                    2 if d == folder else 1
                ):
                    break
                time.sleep(0.05)
            p.send_signal(sig)
        for p, d in zip(procs, (folder, fresh), strict=True):
            err = p.communicate(timeout=120)[1]
            lines = err.strip().splitlines()
            assert p.returncode == code and len(lines) == 1 and word in lines[0], err
            assert "Traceback" not in err
        assert (folder / "reference.json").read_text() == old["reference.json"]
        assert not [p.name for p in folder.iterdir() if ".tmp" in p.name]
        man = json.loads((folder / cli.MANIFEST).read_text())
        assert list(man["runs"]) == ["20000101T000000Z-1"]  # the interrupted run left no trace
        assert not fresh.exists()  # created by the interrupted run, nothing in it: removed


def test_internal_error_one_line_exit_1_traceback_only_with_debug(tmp_path):
    code = "from experiments.common import cli\ncli.run(lambda argv: {}['no such key'])"
    for extra, has_tb in (([], False), (["--debug"], True)):
        r = subprocess.run(
            [sys.executable, "-c", code, *extra], env=ENV, capture_output=True, text=True
        )
        assert r.returncode == 1, r.stderr
        assert ("Traceback" in r.stderr) == has_tb
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("error: internal error: KeyError")
        if not has_tb:
            assert len(r.stderr.strip().splitlines()) == 1 and "--debug" in last


# ---- in-process: strict JSON, atomic writes, the cache, the library's entry points


def test_strict_json_nonfinite_becomes_null_with_its_place(tmp_path):
    f = cli.write_json(tmp_path / "x.json", {"a": [1.0, float("nan")], "b": {"c": -math.inf}})
    text = f.read_text()
    d = json.loads(text, parse_constant=lambda t: pytest.fail(f"token {t} in {text}"))
    assert d["a"] == [1.0, None] and d["b"]["c"] is None
    assert d["nonfinite_values"] == {"/a/1": "nan", "/b/c": "-inf"}
    assert d["run"]["jaxacro_version"] and "params" in d["run"] and "command" in d["run"]


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    f = tmp_path / "fig.png"
    f.write_text("old")
    with pytest.raises(KeyboardInterrupt), cli.atomic(f) as tmp:
        tmp.write_text("half")
        raise KeyboardInterrupt
    assert f.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["fig.png"]
    with pytest.raises(TypeError):  # not JSON-able: nothing written
        cli.write_json(f, {"a": object()})
    assert f.read_text() == "old"


def test_cache_is_recomputed_when_it_does_not_match(tmp_path):
    f = tmp_path / "gains.json"
    payload = {"box": {"K": [1.0, 2.0, 3.0, 4.0]}}
    cli.write_cache(f, DEFAULT_PARAMS, "designs", payload)
    assert cli.read_cache(f, DEFAULT_PARAMS, "designs") == (payload, "")
    other = DEFAULT_PARAMS.replace(g=9.7)
    assert cli.read_cache(f, other, "designs")[1] == "computed for other parameters"
    text = f.read_text()
    f.write_text(text[: len(text) // 2])
    assert cli.read_cache(f, DEFAULT_PARAMS, "designs")[1].startswith("unreadable")
    f.write_text(text.replace("4.0", "5.0"))
    assert "checksum" in cli.read_cache(f, DEFAULT_PARAMS, "designs")[1]
    f.write_text(text)

    def shape(p):
        return None if len(p["box"]["K"]) == 5 else "K must have 4 entries... of 5"

    assert cli.read_cache(f, DEFAULT_PARAMS, "designs", shape)[1].startswith("K must")
    # the gains cache of the tracking experiments: a K of the wrong shape is not used
    from experiments import common as C

    gains = {n: {"K": [-1.0, -2.0, -3.0, -4.0], "norm": 5.5, "certified": True} for n in C.DESIGNS}
    C.write_gains(tmp_path, DEFAULT_PARAMS, gains)
    assert cli.read_cache(f, DEFAULT_PARAMS, "designs", C._check_gains) == (gains, "")
    gains["box"]["K"] = [1.0, 2.0]
    C.write_gains(tmp_path, DEFAULT_PARAMS, gains)
    assert "K of box" in cli.read_cache(f, DEFAULT_PARAMS, "designs", C._check_gains)[1]


def test_params_validates_types_and_values_but_not_pytree_rebuilds():
    import jax
    import jax.numpy as jnp

    from jaxacro.model import dynamics

    for bad, word in (
        (True, "real number"),
        (None, "real number"),
        ("4.7", "real number"),
        (jnp.asarray(-4.7), "positive"),
        (np.array([1.0, np.nan]), "finite"),
        (1e-300, "outside"),
        (1e300, "outside"),
    ):
        with pytest.raises(InputError, match=word):
            DEFAULT_PARAMS.replace(m1=bad)
    with pytest.raises(InputError, match="one shape"):
        DEFAULT_PARAMS.replace(m1=np.ones(2), m2=np.ones(3))
    x = jnp.array([0.1, np.pi, 1.0, -1.0])
    # built under jit/vmap from traced leaves, and rebuilt by grad (negative cotangents)
    f = jax.jit(jax.vmap(lambda m: dynamics(DEFAULT_PARAMS.replace(m1=m), x, 0.5)))
    np.testing.assert_allclose(
        f(jnp.array([DEFAULT_PARAMS.m1]))[0], dynamics(DEFAULT_PARAMS, x, 0.5), rtol=1e-14
    )
    g = jax.grad(lambda p: dynamics(p, x, 0.5)[3])(DEFAULT_PARAMS)
    assert isinstance(g, Params) and any(float(getattr(g, k)) < 0 for k in P_FIELDS)


def test_library_entry_points_name_the_problem():
    from jaxacro import lmi, polytopes, rollout
    from jaxacro.reference import pseudo_passive_step

    K, Q = np.asarray(GAINS["h2-sampling"]), np.eye(4)
    v = np.array([[0.0, 1.4, 0.0]])
    for kw, word in (
        (dict(K=K[:3], vertices=v, Q=Q), "K has shape"),
        (dict(K=K, vertices=v, Q=Q[:3, :3]), "Q has shape"),
        (dict(K=K * np.nan, vertices=v, Q=Q), "K contains non-finite"),
        (dict(K=K, vertices=v, Q=Q * np.nan), "Q contains non-finite"),
        (dict(K=K, vertices=v, Q=np.triu(np.ones((4, 4)))), "symmetric"),
        (dict(K=K, vertices=v, Q=-Q), "positive definite"),
        (dict(K=K, vertices=v[:, :2], Q=Q), "vertices"),
    ):
        with pytest.raises(InputError, match=word):
            lmi.certify(**kw)
    t = np.linspace(0.0, 1.0, 20)
    with pytest.raises(InputError, match="collinear"):
        polytopes.prism(np.stack([t, 1.0 + t, t], axis=1))
    ref = pseudo_passive_step()
    x0 = rollout.initial_state(ref)
    for n_steps in (64.5, True, "64", 0):
        with pytest.raises(InputError, match="n_steps"):
            rollout.RolloutConfig(n_steps=n_steps)
    cfg = rollout.RolloutConfig(n_steps=8)
    for u_max in (np.array([10.0, 10.0]), "10", float("nan"), True, -1.0):
        with pytest.raises(InputError, match="u_max"):
            rollout.rollout(DEFAULT_PARAMS, ref, K, x0, cfg=cfg, u_max=u_max)
    with pytest.raises(InputError, match="x0 contains non-finite"):
        rollout.rollout(DEFAULT_PARAMS, ref, K, x0 * np.nan, cfg=cfg)


def test_params_loader_messages_name_the_file(tmp_path):
    for cid, (content, words) in _params_cases().items():
        f = tmp_path / f"{cid}.json"
        f.write_bytes(content)
        with pytest.raises(InputError) as e:
            cli.load_params(f)
        msg = str(e.value)
        assert str(f) in msg and all(w in msg for w in words), (cid, msg)
    assert cli.load_params(None) is DEFAULT_PARAMS


def test_produced_lists_only_this_runs_files(tmp_path):
    out = cli.out_dir(tmp_path / "res", DEFAULT_PARAMS, command="experiments.test")
    (out / "stale.png").write_text("not written by this run")
    cli.write_text(out / "a.md", "# a")
    with cli.atomic(out / "b.png") as tmp:
        tmp.write_bytes(b"png")
    assert cli.produced(out) == ["a.md", "b.png"]
    man = json.loads((out / cli.MANIFEST).read_text())
    assert set(man["files"]) == {"a.md", "b.png"}
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]
