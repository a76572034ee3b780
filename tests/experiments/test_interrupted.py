"""A command killed at any moment (SIGKILL: no handler runs) leaves its results folder as it was or
visibly incomplete (the ``INCOMPLETE`` marker of experiments.common.cli), never new results beside
stale ones unmarked; the next run of the same configuration completes it and removes what the killed
run left (issue 25 item 5, docs in experiments/common/cli.py).

The commands run as subprocesses (``python -m experiments.NAME``), killed once the manifest lists
a file of theirs.
"""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments.common import cli
from jaxacro.model import DEFAULT_PARAMS
from tests.support.run_cli import run_command

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
OLD_RUN = "20000101T000000Z-1"


def _earlier_run(folder: Path, command: str, argv: list, files: dict) -> None:
    """A complete earlier run of ``command argv`` in ``folder``: its files and their manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    rec = {"command": command, "argv": argv, "params": DEFAULT_PARAMS.to_dict()}
    rec |= {"jaxacro_version": "0.0", "time": "2000", "run_id": OLD_RUN, "pid": 1}
    man = {
        "format": cli.MANIFEST_FORMAT,
        "runs": {OLD_RUN: rec | {"status": "complete"}},
        "files": {},
    }
    for n, t in files.items():
        (folder / n).write_text(t)
        sha = hashlib.sha256(t.encode()).hexdigest()
        man["files"][n] = {"run": OLD_RUN, "bytes": len(t), "sha256": sha}
    (folder / cli.MANIFEST).write_text(json.dumps(man))


def _manifest(folder: Path) -> dict:
    try:
        return json.loads((folder / cli.MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _kill_after_first_file(module: str, argv: list, folder: Path, timeout=240.0) -> str:
    """Starts ``python -m experiments.MODULE argv``, SIGKILLs it as soon as the manifest lists a
    file it wrote; returns its run id."""
    p = subprocess.Popen(
        [sys.executable, "-m", f"experiments.{module}", *argv],
        cwd=folder.parent,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t0, rid = time.time(), None
    try:
        while time.time() - t0 < timeout and p.poll() is None:
            m = _manifest(folder)
            rid = next((r for r, e in m.get("runs", {}).items() if e.get("pid") == p.pid), None)
            if rid and any(e.get("run") == rid for e in m.get("files", {}).values()):
                break
            time.sleep(0.01)
        assert p.poll() is None, f"{module} ended (exit {p.returncode}) before it was killed"
        assert rid, f"{module} wrote nothing within {timeout} s"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    return rid


def _files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def test_killed_main_job_leaves_its_folder_visibly_incomplete(tmp_path):
    """The case of the issue: reproduce killed in a folder that held a complete earlier run with
    its summary README: the README goes before the first new file, the folder is marked."""
    res = tmp_path / "res"
    old = {"README.md": "# jaxacro — an earlier summary\n", "walk.json": '{"old": 1}'}
    _earlier_run(res, "experiments.reproduce", ["--quick", "--out", "res"], old)
    rid = _kill_after_first_file("reproduce", ["--quick", "--out", "res"], res)
    names = set(_files(res))
    assert cli.INCOMPLETE in names and "README.md" not in names, names
    assert rid in (res / cli.INCOMPLETE).read_text()
    man = _manifest(res)
    assert man["runs"][rid]["status"] == "running"  # what the killed run left: no finish
    mine = [n for n, e in man["files"].items() if e["run"] == rid]
    assert mine and "README.md" not in man["files"]
    for n, e in man["files"].items():  # every listed file is whole (atomic writes)
        assert hashlib.sha256((res / n).read_bytes()).hexdigest() == e["sha256"] or (
            e["run"] == OLD_RUN
        )


def test_killed_command_then_rerun_completes_and_removes_what_it_left(tmp_path):
    """A single command (the same ``cli.out_dir``): killed after its first file, the folder is
    marked; a run killed before its first file leaves the folder as it was; the next complete
    run of the same configuration removes the marker and the killed run's files it did not
    rewrite, and reports the earlier state on stderr."""
    res = tmp_path / "res"
    argv = ["--n-samples", "8", "--out", "res"]
    old = {"reference.json": '{"old": 1}', "mine.txt": "a user's file"}
    _earlier_run(res, "experiments.reference", argv[:2], {"reference.json": old["reference.json"]})
    (res / "mine.txt").write_text(old["mine.txt"])
    before = _files(res)

    # killed right after claiming the folder, before writing: the results are as they were
    p = subprocess.Popen(
        [sys.executable, "-m", "experiments.reference", *argv],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t0 = time.time()
    while time.time() - t0 < 120 and len(_manifest(res).get("runs", {})) < 2:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    after = _files(res)
    assert cli.INCOMPLETE not in after
    assert {n: t for n, t in after.items() if n != cli.MANIFEST} == {
        n: t for n, t in before.items() if n != cli.MANIFEST
    }

    # killed after its first file: marked
    rid = _kill_after_first_file("reference", argv, res)
    assert (res / cli.INCOMPLETE).exists()
    man = _manifest(res)
    # a file the killed run wrote that the next run will not write again
    (res / "left.json").write_text("{}")
    man["files"]["left.json"] = {"run": rid, "bytes": 2, "sha256": ""}
    (res / cli.MANIFEST).write_text(json.dumps(man))

    code, stderr = run_command("reference", ["--n-samples", "8", "--out", str(res)])
    assert code == 0, stderr
    assert "left incomplete by an earlier run" in stderr
    names = set(_files(res))
    assert names == {cli.MANIFEST, "reference.json", "reference.png", "mine.txt"}, names
    man = _manifest(res)
    (new,) = man["runs"]
    assert new != rid and man["runs"][new]["status"] == "complete"
    assert {e["run"] for e in man["files"].values()} == {new}
    assert (res / "mine.txt").read_text() == old["mine.txt"]  # not the manifest's: kept


def test_stopped_or_failed_after_writing_stays_marked(tmp_path):
    """In-process: a run that wrote a file and then failed leaves the marker and its record;
    one that writes nothing leaves no marker."""
    argv = ["--n-samples", "8", "--a", "3", "--out", str(tmp_path / "a")]
    code, _ = run_command("reference", argv)  # fails in validation, before writing
    assert code == 2 and not (tmp_path / "a").exists()

    def writes_then_fails(argv):
        out = cli.out_dir(tmp_path / "b", DEFAULT_PARAMS)
        cli.write_json(out / "x.json", {"a": 1})
        raise ValueError("--thing 3 is not allowed")

    cli._RUN = cli._Run()
    try:
        cli.run(writes_then_fails, [])
    except SystemExit as e:
        assert e.code == 2
    b = tmp_path / "b"
    assert (b / cli.INCOMPLETE).exists() and (b / "x.json").exists()
    (rec,) = _manifest(b)["runs"].values()
    assert rec["status"] == "failed" and "--thing" in rec["error"]
