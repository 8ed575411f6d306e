"""Sweeps on Ray: the closed-loop sweep split into tasks over seed chunks, on one machine or a cluster.

    import ray, confmerge
    ray.init()                                   # or ray.init(address="auto") / RAY_ADDRESS=...
    table = confmerge.sweep(["conformal", "naive"], eps=[0.1], seeds=1000, executor="ray")

Each task runs the Rust sweep (``confmerge.sweep``) on one chunk of seeds for every policy and
eps, with its rayon pool sized to the task's ``num_cpus``; the model and calibration are put in
Ray's object store once and every task reads them from there. Tasks finish in any order; the
table is put back in the local sweep's order (cells in policy and eps order, seeds in the order
given), so it equals the local sweep's value for value: each episode depends on its seed alone.
A policy that learns across episodes (``adaptive``) runs its whole cell in one task, in seed
order, as the local sweep does. A task whose worker dies is retried (``max_retries``); with
``cache_dir`` every finished chunk is saved there (a temporary file, then a rename) and a rerun
with the same arguments reuses it, so an interrupted sweep resumes where it stopped.

Needs Ray (``pip install confmerge[ray]``).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
from typing import Any

import numpy as np

from . import _checks, _confmerge
from ._binding import _config_json, _table, policies as _registry

__all__ = ["evaluate_chunks", "sweep"]

#: Set to a file path, makes the first task to start exit its worker process (and create the
#: file): how the tests check that a killed task is retried. Never set outside tests.
FAIL_ONCE_ENV = "CONFMERGE_RAY_FAIL_ONCE"


#: The tools a worker process built, by the key of their inputs: a worker that runs several
#: chunks reads the calibration once.
_WORKER_TOOLS: dict[str, Any] = {}


def _start(num_cpus: Any, max_retries: Any) -> tuple[int, int]:
    """Checks a task's ``num_cpus`` and ``max_retries`` (of ``ray_options``) before any task is
    sent, joins or starts Ray, and refuses a ``num_cpus`` the cluster cannot give (such a task
    would wait for its CPUs forever)."""
    import ray

    num_cpus = _checks.count("ray_options num_cpus", num_cpus, 1)
    max_retries = _checks.count("ray_options max_retries", max_retries, 0)
    if not ray.is_initialized():
        ray.init()  # joins the cluster of RAY_ADDRESS if set, else starts a local one
    available = ray.cluster_resources().get("CPU", 0)
    if num_cpus > available:
        raise ValueError(f"ray_options num_cpus={num_cpus} per task, but the Ray cluster has {available:g} CPUs: no task could start")
    return num_cpus, max_retries


def _run_chunk(key: str, files: tuple[str, bytes, str, bool, str | None], names: list[str], eps: list[float], seeds: list[int], threads: int) -> dict[str, Any]:
    marker = os.environ.get(FAIL_ONCE_ENV)
    if marker and not os.path.exists(marker):
        pathlib.Path(marker).touch()
        os._exit(1)  # a worker killed mid-task
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    tools = _WORKER_TOOLS.get(key)
    if tools is None:
        tools = _WORKER_TOOLS.setdefault(key, _confmerge.Tools.from_files(*files))
    table = tools.sweep(names, eps, seeds)
    return _table(table)


def _files(model_dir: str | None) -> tuple[str, bytes]:
    if model_dir is None:
        return _confmerge.reference_files()
    folder = pathlib.Path(model_dir)
    model = folder / "model.json"
    if not model.exists():
        raise FileNotFoundError(f"no model.json in {folder}: make one with `confmerge reproduce --out {folder}`")
    return model.read_text(), (folder / "calibration.bin").read_bytes()


#: Keys of a cached chunk's file that are not columns of its table.
_FINGERPRINT, _CHECKSUM = "__fingerprint__", "__checksum__"


def _checksum(table: dict[str, np.ndarray]) -> str:
    """SHA-256 of a chunk's table: every column's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(table):
        column = np.ascontiguousarray(table[name])
        digest.update(json.dumps([name, column.dtype.str, column.shape]).encode())
        digest.update(column.tobytes())
    return digest.hexdigest()


def _save(path: pathlib.Path, table: dict[str, np.ndarray], fingerprint: str) -> None:
    """Saves a chunk with the fingerprint of the job that made it and its table's checksum (a
    temporary file, then a rename), as a sweep cell is saved with its own."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **table, **{_FINGERPRINT: np.array(fingerprint), _CHECKSUM: np.array(_checksum(table))})
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def _load(path: pathlib.Path, fingerprint: str, expected: dict[str, np.ndarray | None]) -> dict[str, np.ndarray] | None:
    """A cached chunk if it is the one this job would make, else ``None`` (absent, damaged, of
    another job, edited, or not the job's rows: run the chunk again). ``expected`` has the
    job's columns as keys and its rows' ``policy``, ``eps`` and ``seed`` (see ``_job_rows``)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            table = {k: data[k] for k in data.files}
        stamp, checksum = str(table.pop(_FINGERPRINT)[()]), str(table.pop(_CHECKSUM)[()])
    except Exception:
        # A damaged zip raises whatever zipfile meets in it (BadZipFile, NotImplementedError,
        # struct.error, MemoryError, ...); for a cache each is the same: a miss.
        return None
    if stamp != fingerprint or checksum != _checksum(table) or table.keys() != expected.keys():
        return None
    if any(column.ndim != 1 or column.dtype.kind not in "biufU" or len(column) != len(expected["seed"]) for column in table.values()):
        return None
    if table["seed"].dtype != np.uint64 or table["policy"].dtype.kind != "U":
        return None
    same_rows = np.array_equal(table["policy"], expected["policy"]) and np.array_equal(table["seed"], expected["seed"])
    if not same_rows or not np.array_equal(table["eps"].astype(float), expected["eps"], equal_nan=True):
        return None
    return table


def _job_rows(names: list[str], eps: list[float], seeds: list[int], uses_eps: dict[str, bool], columns: list[str]) -> dict[str, np.ndarray | None]:
    """What a job's table holds: its ``columns`` and each row's ``policy``, ``eps`` and
    ``seed``, in the Rust sweep's order (policy, eps, then seeds; NaN eps for a policy without
    one)."""
    cells = [(p, float(e)) for p in names for e in (eps if uses_eps[p] else [float("nan")])]
    rows: dict[str, np.ndarray | None] = dict.fromkeys(columns)
    rows["policy"] = np.array([p for p, _ in cells for _ in seeds], dtype=str)
    rows["eps"] = np.array([e for _, e in cells for _ in seeds], dtype=float)
    rows["seed"] = np.array([s for _ in cells for s in seeds], dtype=np.uint64)
    return rows


def sweep(
    policies: list[str],
    eps: list[float],
    seeds: list[int],
    model_dir: str | None,
    config: dict[str, Any],
    scenario: str | None = None,
    shift: bool = False,
    chunk_size: int = 100,
    num_cpus: int = 1,
    max_retries: int = 3,
    cache_dir: str | None = None,
) -> dict[str, np.ndarray]:
    """The sweep of ``confmerge.sweep`` on Ray (called by it with ``executor="ray"``; see the
    module doc). ``chunk_size`` seeds per task, ``num_cpus`` CPUs (and rayon threads) per task."""
    import ray

    chunk_size = _checks.count("ray_options chunk_size", chunk_size, 1)
    num_cpus, max_retries = _start(num_cpus, max_retries)
    model_json, calibration = _files(model_dir)
    origin = None if model_dir is None else str(model_dir)
    config_json = _config_json(config, scenario)
    tools = _confmerge.Tools.from_files(model_json, calibration, config_json, shift, origin)
    # The local sweep of no seeds checks the names and eps exactly as the local path does (a
    # ValueError here, before any task starts) and gives the columns of an empty table.
    empty = _table(tools.sweep(policies, eps, []))
    if not policies or not seeds:
        return empty
    uses_eps = {p["name"]: p["uses_eps"] for p in _registry()}
    learning = [p for p in policies if tools.learns(p, eps[0] if eps else 0.1)]
    plain = [p for p in policies if p not in learning]
    # Tasks: every plain policy on each chunk of seeds; each learning policy on all seeds. A
    # job is (policies, index of its first seed, its seeds).
    jobs = [(plain, i, seeds[i : i + chunk_size]) for i in range(0, len(seeds), chunk_size)] if plain else []
    jobs += [([p], 0, seeds) for p in learning]
    inputs = hashlib.sha256(json.dumps([config_json, shift, _confmerge.CODE_VERSION]).encode())
    inputs.update(model_json.encode())
    inputs.update(calibration)
    key = inputs.copy()
    key.update(json.dumps([policies, eps, seeds, chunk_size]).encode())
    cache = pathlib.Path(cache_dir) / key.hexdigest()[:16] if cache_dir else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
        # The columns every chunk has: those of one episode's table (an empty sweep has none).
        columns = list(_table(tools.sweep(policies[:1], eps[:1], seeds[:1])))
    results: dict[int, dict[str, np.ndarray]] = {}
    files = ray.put((model_json, calibration, config_json, bool(shift), origin))
    task = ray.remote(num_cpus=num_cpus, max_retries=max_retries, retry_exceptions=False)(_run_chunk)
    pending = {}
    # A chunk file is tied to its job by a fingerprint of the sweep's key, its index and its
    # seeds, and to its content by a checksum; what fails either is run again.
    stamps = [hashlib.sha256(key.digest() + json.dumps([j, names, chunk]).encode()).hexdigest() for j, (names, _, chunk) in enumerate(jobs)]
    for j, (names, _, chunk) in enumerate(jobs):
        cached = _load(cache / f"chunk{j}.npz", stamps[j], _job_rows(names, eps, chunk, uses_eps, columns)) if cache else None
        if cached is not None:
            results[j] = cached
        else:
            pending[task.remote(inputs.hexdigest(), files, names, list(eps), list(chunk), num_cpus)] = j
    while pending:  # completion order
        done, _ = ray.wait(list(pending), num_returns=1)
        j = pending.pop(done[0])
        results[j] = ray.get(done[0])
        if cache:
            _save(cache / f"chunk{j}.npz", results[j], stamps[j])
    return _merge(policies, eps, uses_eps, jobs, results)


def _merge(
    policies: list[str],
    eps: list[float],
    uses_eps: dict[str, bool],
    jobs: list[tuple[list[str], int, list[int]]],
    results: dict[int, dict[str, np.ndarray]],
) -> dict[str, np.ndarray]:
    """The chunks' rows in the local sweep's order: cells (policy, then eps), seeds as given
    (a row's place in its cell is its job's first seed index plus its place in the job's cell,
    so repeated seeds keep their order too)."""
    # A cell is (policy, eps), eps None for a policy without one (its rows carry NaN).
    cells: list[tuple[str, float | None]] = []
    for p in policies:
        if uses_eps[p]:
            cells.extend((p, float(e)) for e in eps)
        else:
            cells.append((p, None))
    cell_index = {cell: c for c, cell in enumerate(cells)}
    parts, keys = [], []
    for j, (_, first, _) in enumerate(jobs):
        table = results[j]
        seen: dict[int, int] = {}
        for p, e in zip(table["policy"], table["eps"]):
            cell = cell_index[(str(p), float(e) if uses_eps[str(p)] else None)]
            keys.append((cell, first + seen.get(cell, 0)))
            seen[cell] = seen.get(cell, 0) + 1
        parts.append(table)
    order = sorted(range(len(keys)), key=keys.__getitem__)
    columns = parts[0].keys() if parts else []
    return {name: np.concatenate([p[name] for p in parts])[order] for name in columns}


def _evaluate_chunk(run: Any, agent: Any, kind: str, label: str, eps: float, seeds: list[int], setup: dict[str, Any], files: Any, threads: int) -> str:
    """One chunk of ``confmerge.evaluate`` on a worker, run by ``run`` (evaluation's, handed in
    so that this module needs nothing of it): its rows as CSV text (exact floats)."""
    marker = os.environ.get(FAIL_ONCE_ENV)
    if marker and not os.path.exists(marker):
        pathlib.Path(marker).touch()
        os._exit(1)  # a worker killed mid-task
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    tools = None
    if files is not None:
        key = hashlib.sha256(repr(files[2:]).encode() + files[0].encode() + files[1]).hexdigest()
        tools = _WORKER_TOOLS.get(key)
        if tools is None:
            tools = _WORKER_TOOLS.setdefault(key, _confmerge.Tools.from_files(*files))
    return run(agent, kind, tools, label, eps, seeds, setup).csv()


def evaluate_chunks(
    run: Any,
    agent: Any,
    kind: str,
    label: str,
    eps: float,
    chunks: list[list[int]],
    setup: dict[str, Any],
    model_dir: str | None,
    shift: bool,
    num_cpus: int = 1,
    max_retries: int = 3,
):
    """``confmerge.evaluate``'s chunks as Ray tasks, each run by ``run(agent, kind, tools, label,
    eps, seeds, setup)`` (called by it with ``executor="ray"``): the
    agent is put in the object store once (pickled) and every task reads it from there. Yields
    ``(index, EpisodeTable)`` as chunks finish, in completion order; the caller puts them back in
    seed order. Each chunk's rows depend on its seeds alone, so the table equals the local one."""
    import ray

    if not chunks:
        _checks.count("ray_options num_cpus", num_cpus, 1)
        _checks.count("ray_options max_retries", max_retries, 0)
        return
    num_cpus, max_retries = _start(num_cpus, max_retries)
    files = None
    if setup["shield"] is not None:
        origin = None if model_dir is None else str(model_dir)
        files = ray.put((*_files(model_dir), setup["config_json"], bool(shift), origin))
    agent_ref = ray.put(agent)
    task = ray.remote(num_cpus=num_cpus, max_retries=max_retries, retry_exceptions=False)(_evaluate_chunk)
    pending = {task.remote(run, agent_ref, kind, label, eps, chunk, setup, files, num_cpus): j for j, chunk in enumerate(chunks)}
    while pending:  # completion order
        done, _ = ray.wait(list(pending), num_returns=1)
        j = pending.pop(done[0])
        part = _confmerge.EpisodeTable(setup["config_json"])
        part.add_csv(ray.get(done[0]))
        yield j, part
