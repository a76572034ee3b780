"""Sweeps across processes and hosts: ``jax.distributed`` and one global device mesh.

Every process runs the same program (JAX's multi-controller model). The N seeded draws of a
sweep are made identically everywhere (``jaxacro.montecarlo.draw``); the sweep is laid out as a
global batch over the mesh of all devices of all processes, ``NamedSharding(Mesh(devices,
("batch",)), P("batch"))``, and each process integrates the rows its own devices hold. The
per-trajectory outcomes are put back together as one global array
(``jax.make_array_from_process_local_data``) and gathered on every process
(``multihost_utils.process_allgather``), so the merged outcomes — and any statistic of them —
are those of a single-process run of the same draws (same compiled chunk program per row).

Launch (docs/distributed.md §1–§2):
  * local: ``launch_local(n, module, argv)`` starts n copies of ``python -m module argv`` on
    this machine with the coordinator on 127.0.0.1 and a free port (``--processes N`` of
    ``experiments.montecarlo``);
  * cluster: start one process per host (or per accelerator) with ``JAXACRO_COORDINATOR``
    (host:port of process 0), ``JAXACRO_NUM_PROCESSES`` and ``JAXACRO_PROCESS_ID`` set;
    ``initialize()`` reads them.

Backends: nothing here assumes CPU. On CPU the cross-process collectives use gloo
(``jax_cpu_collectives_implementation``, set only when the platform is CPU); on GPU JAX uses
its own (NCCL) collectives.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from . import validate as V
from .errors import InputError, JaxacroError, SolverError

__all__ = [
    "ENV_COORDINATOR",
    "ENV_NUM_PROCESSES",
    "ENV_PROCESS_ID",
    "is_worker",
    "is_secondary",
    "launch_or_join",
    "initialize",
    "process_index",
    "process_count",
    "is_main_process",
    "batch_sharding",
    "shard_rows",
    "gather_rows",
    "from_main",
    "map_sharded",
    "evaluate",
    "launch_local",
]

ENV_COORDINATOR = "JAXACRO_COORDINATOR"
ENV_NUM_PROCESSES = "JAXACRO_NUM_PROCESSES"
ENV_PROCESS_ID = "JAXACRO_PROCESS_ID"


def is_worker() -> bool:
    """Whether this process was started as one of several (the environment names a cluster)."""
    return ENV_COORDINATOR in os.environ


def is_secondary() -> bool:
    """Whether this is one of several processes but not process 0, from the environment alone
    (no JAX call): such a process computes its share and leaves the outputs to process 0."""
    return is_worker() and os.environ.get(ENV_PROCESS_ID, "0") != "0"


def launch_or_join(n: int, module: str, argv: list[str]) -> bool:
    """The start of a command with ``--processes n``: in a plain process with n > 1, runs n
    copies of ``python -m module argv`` (``launch_local``) and returns True (the caller then
    reads what process 0 wrote); otherwise joins the cluster the environment names, if any
    (``initialize``), and returns False (the caller does the work)."""
    n = V.count("n (processes)", n)
    if n > 1 and not is_worker():
        launch_local(n, module, argv)
        return True
    initialize()
    return False


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """``jax.distributed.initialize`` from the arguments or the ``JAXACRO_*`` environment.

    Call before any JAX computation. Does nothing (returns False) when neither names a
    coordinator (a single-process run) or when JAX's distributed client is already up.

    Args:
      coordinator: "host:port" of process 0.
      num_processes: number of processes (≥ 1).
      process_id: this process's index in [0, num_processes).
    Returns:
      True if this call initialised the distributed system.
    """
    import jax

    env = os.environ
    coordinator = coordinator or env.get(ENV_COORDINATOR)
    if coordinator is None:
        return False
    if not isinstance(coordinator, str) or ":" not in coordinator:
        raise InputError(f"coordinator must be 'host:port', got {V.show(coordinator)}")
    for name, v in (("num_processes", num_processes), ("process_id", process_id)):
        V.count(name, v, lo=0, none=True)
    try:
        n = int(num_processes if num_processes is not None else env[ENV_NUM_PROCESSES])
        pid = int(process_id if process_id is not None else env[ENV_PROCESS_ID])
    except (KeyError, ValueError):
        raise InputError(
            f"{ENV_COORDINATOR} is set but {ENV_NUM_PROCESSES} / {ENV_PROCESS_ID} are not integers"
        ) from None
    if not (n >= 1 and 0 <= pid < n):
        raise InputError(f"process id {pid} out of range for {n} processes")
    if jax.distributed.is_initialized():
        return False
    # the CPU client's cross-process collectives (gloo); the GPU backend ignores this setting
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=n, process_id=pid)
    return True


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_main_process() -> bool:
    """Process 0 (the one that writes the outputs)."""
    return process_index() == 0


def batch_sharding():
    """The batch axis split over every device of every process (ordered by process)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def _layout(n: int):
    """(padded global length, this process's [lo, hi) in it) of a batch of n rows."""
    import jax

    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise InputError(f"the batch must have at least one row, got {n}")
    nd = jax.device_count()
    n_pad = -(-n // nd) * nd
    idx = batch_sharding().addressable_devices_indices_map((n_pad,))
    starts = sorted(s[0].start or 0 for s in idx.values())
    stops = sorted(s[0].stop if s[0].stop is not None else n_pad for s in idx.values())
    lo, hi = starts[0], stops[-1]
    if hi - lo != sum(b - a for a, b in zip(starts, stops)):
        raise SolverError("this process's devices do not hold one contiguous block of the batch")
    return n_pad, lo, hi


def shard_rows(n: int) -> np.ndarray:
    """Indices (into the n rows) this process integrates: its block of the global batch, the
    padding rows repeating row n − 1 (so that every process has a block of the same size)."""
    n = V.count("n (rows)", n)
    _, lo, hi = _layout(n)
    return np.minimum(np.arange(lo, hi), n - 1)


def gather_rows(local: np.ndarray, n: int) -> np.ndarray:
    """The global (n, …) array from every process's block (``shard_rows`` order), on every
    process: one global array over ``batch_sharding()``, then ``process_allgather``."""
    import jax
    from jax.experimental import multihost_utils

    local = np.asarray(local)
    n = V.count("n (rows)", n)
    n_pad, lo, hi = _layout(n)
    if local.shape[0] != hi - lo:
        raise InputError(f"expected {hi - lo} local rows, got {local.shape[0]}")
    if jax.process_count() == 1:
        return local[:n]
    glob = jax.make_array_from_process_local_data(
        batch_sharding(), local, (n_pad,) + local.shape[1:]
    )
    return np.asarray(multihost_utils.process_allgather(glob, tiled=True))[:n]


def from_main(fn: Callable, template):
    """``fn()`` computed on process 0 and broadcast to all (others pass ``template``, a pytree
    of arrays with the result's shapes and dtypes). One process: just ``fn()``."""
    import jax
    from jax.experimental import multihost_utils

    if not callable(fn):
        raise InputError(f"fn must be callable, got {V.show(fn)}")
    if jax.process_count() == 1:
        return fn()
    value = fn() if jax.process_index() == 0 else template
    out = multihost_utils.broadcast_one_to_all(value)
    return jax.tree.map(np.asarray, out)


def map_sharded(fn: Callable, n: int):
    """Runs ``fn(rows)`` (rows: indices into n rows → a NamedTuple of arrays with a leading
    row axis) on this process's block and merges the blocks of all processes.

    Args:
      fn: rows (k,) → NamedTuple, tuple or dict of numpy arrays of leading size k.
      n: total number of rows.
    Returns:
      The merged result: the same type with leading size n, identical on every process.
    """
    if not callable(fn):
        raise InputError(f"fn must be callable, got {V.show(fn)}")
    rows = shard_rows(n)
    out = fn(rows)
    if isinstance(out, dict):
        return {k: gather_rows(np.asarray(v), n) for k, v in out.items()}
    merged = [gather_rows(np.asarray(v), n) for v in out]
    return type(out)(*merged) if hasattr(out, "_fields") else type(out)(merged)


def evaluate(plant, ref, K, sample, *, progress=None, **kw):
    """``jaxacro.montecarlo.evaluate`` of one (K, u_max) sweep, its draws split over all
    processes (``map_sharded``); the merged ``Outcome`` on every process. Keyword arguments
    go to ``montecarlo.evaluate``; ``progress`` is reported by process 0 only (its block)."""
    from . import montecarlo as mc

    V.instance("sample", sample, mc.Sample, "a montecarlo.Sample (montecarlo.draw)")
    if process_count() == 1:
        return mc.evaluate(plant, ref, K, sample, progress=progress, **kw)

    def run(rows):
        block = mc.Sample(*(np.asarray(a)[rows] for a in sample))
        prog = progress if is_main_process() else None
        return mc.evaluate(plant, ref, K, block, progress=prog, **kw)

    return map_sharded(run, sample.n)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def launch_local(n: int, module: str, argv: list[str], timeout: float | None = None) -> int:
    """Starts n processes ``python -m module argv`` on this machine as one JAX cluster.

    The coordinator listens on 127.0.0.1 (a free port); process i gets ``JAXACRO_PROCESS_ID``
    = i. Process 0 keeps this terminal's stdout; the others' stdout is discarded (their stderr
    is kept, prefixed by nothing: progress is printed by process 0 only). If one process fails
    the others are stopped.

    Returns:
      0 on success; raises ``JaxacroError`` naming the first process that failed.
    """
    n = V.count("n (the number of processes)", n)
    if not isinstance(module, str) or not module:
        raise InputError(f"module must be a module name (str), got {V.show(module)}")
    if isinstance(argv, str) or not all(isinstance(a, str) for a in argv):
        raise InputError(f"argv must be a list of strings, got {V.show(argv)}")
    timeout = V.number("timeout", timeout, positive=True, none=True)
    env = dict(os.environ)
    env[ENV_COORDINATOR] = f"127.0.0.1:{_free_port()}"
    env[ENV_NUM_PROCESSES] = str(n)
    procs = []
    for i in range(n):
        env_i = dict(env, **{ENV_PROCESS_ID: str(i)})
        out = None if i == 0 else subprocess.DEVNULL
        procs.append(subprocess.Popen([sys.executable, "-m", module, *argv], env=env_i, stdout=out))
    t0 = time.monotonic()
    failed = None
    while any(p.poll() is None for p in procs):
        bad = [i for i, p in enumerate(procs) if p.poll() not in (None, 0)]
        late = timeout is not None and time.monotonic() - t0 > timeout
        if bad or late:
            failed = bad[0] if bad else "timeout"
            for p in procs:
                if p.poll() is None:
                    p.kill()
            break
        time.sleep(0.05)
    codes = [p.wait() for p in procs]
    if failed is None and any(codes):
        failed = next(i for i, c in enumerate(codes) if c)
    if failed is not None:
        raise JaxacroError(
            f"local launch of {module}: process {failed} failed (exit codes {codes})"
        )
    return 0
