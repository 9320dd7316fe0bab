"""Campaigns: many cycles solved one after another, in local processes, or on a Dask cluster.

Every engine runs the same task, :func:`solve_task`, on one manifest path and returns an
:class:`Outcome` (the cycle's JSON document, or the error that stopped it); outcomes come back in
input order, so the results do not depend on the engine or on the number of workers. A worker
loads a catalog once (``dzc.catalog.load_catalog`` is cached per process and workers live for the
whole run), not once per cycle.

Engines
-------
``jobs=1``
    in this process.
``jobs=N``
    ``N`` worker processes (fork where the platform has it: workers start in milliseconds).
``scheduler="local"``
    a ``dask.distributed.LocalCluster`` of ``jobs`` single-threaded worker processes on 127.0.0.1.
``scheduler="tcp://host:8786"``
    an existing Dask cluster (``dask scheduler`` / ``dask worker``, dask-jobqueue, ...): its workers must
    have dzc installed and see the manifests under the same paths (a shared file system).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

__all__ = ["CampaignRun", "Outcome", "default_jobs", "run_cycles", "solve_document", "solve_task"]


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _site_name(path: Path) -> str | None:
    """``site.name`` of a manifest file (JSON or TOML), None when it has none or cannot be read."""
    try:
        text = Path(path).read_bytes()
        if Path(path).suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text.decode("utf-8"))
        else:
            doc = json.loads(text)
        name = (doc.get("site") or {}).get("name")
        return name if isinstance(name, str) and name else None
    except (OSError, ValueError, AttributeError):
        return None


def solve_document(path: str | os.PathLike, mode: str = "common", compare: bool = False,
                   keep_objects: bool = False):
    """Solve one manifest and return its JSON document (with ``site.name`` when the manifest has one).

    With ``keep_objects`` returns ``(cycle, result, manifest, doc)``: what writing the cycle's folder needs.
    """
    from .cli import solve_manifest
    from .io.manifest import load_manifest

    manifest = load_manifest(Path(path)) if keep_objects else Path(path)
    cycle, result, doc = solve_manifest(manifest, mode, compare=compare)
    doc["manifest"] = str(path)
    name = _site_name(Path(path))
    if name:
        doc["site"]["name"] = name
    return (cycle, result, manifest, doc) if keep_objects else doc


@dataclass(frozen=True)
class Outcome:
    """One cycle of a campaign: ``doc`` when solved, else ``error`` (one line); ``worker`` the process id
    that ran it and ``catalog_loads`` how many catalog loads that process had made by then; ``objects``
    ``(cycle, result, manifest)`` when asked for."""

    manifest: str
    doc: dict | None
    error: str | None
    worker: int
    catalog_loads: int
    objects: tuple | None = None

    def __bool__(self) -> bool:
        return self.doc is not None


def solve_task(path: str, mode: str = "common", compare: bool = False, keep_objects: bool = False) -> Outcome:
    """One cycle, never raising: the engines' task. Bad input and internal errors alike become ``error``."""
    from .catalog import load_catalog
    from .io.errors import InputError

    objects = None
    try:
        got = solve_document(path, mode, compare, keep_objects)
        if keep_objects:
            *objects, doc = got
            objects = tuple(objects)
        else:
            doc = got
        error = None
    except (InputError, ValueError) as exc:
        doc, error = None, _first_line(exc)
    except Exception as exc:  # a bug of ours: reported for this cycle, the others go on
        doc, error = None, f"{path}: internal error {exc.__class__.__name__}: {_first_line(exc)}"
    return Outcome(str(path), doc, error, os.getpid(), load_catalog.cache_info().misses, objects)


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text.strip() else exc.__class__.__name__


@dataclass(frozen=True)
class CampaignRun:
    """Outcomes in input order, the engine that ran them and its wall time."""

    outcomes: tuple[Outcome, ...]
    engine: str
    wall_s: float

    @property
    def docs(self) -> list[dict]:
        return [o.doc for o in self.outcomes if o]

    @property
    def failed(self) -> list[dict]:
        return [{"manifest": o.manifest, "error": o.error} for o in self.outcomes if not o]


Progress = Callable[[int, int, str], None]  # (done, total, manifest just finished)


def run_cycles(paths, jobs: int | None = None, scheduler: str | None = None, mode: str = "common",
               compare: bool = False, keep_objects: bool = False, progress: Progress | None = None) -> CampaignRun:
    """Solve every manifest of ``paths``; see the module's docstring for the engines.

    Parameters
    ----------
    jobs : int, optional
        Worker processes (default: the cores of this machine); with ``scheduler="local"`` the cluster's workers.
    scheduler : str, optional
        ``"local"`` or the address of a Dask scheduler (``tcp://127.0.0.1:8786``).
    keep_objects : bool
        Also return each cycle's ``(cycle, result, manifest)`` (to write its output folder).
    progress : callable, optional
        ``progress(done, total, manifest)`` after each cycle, in completion order.
    """
    paths = [str(Path(p).absolute()) for p in paths]
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    args = (mode, compare, keep_objects)
    t0 = time.perf_counter()
    if scheduler:
        outcomes, engine = _run_dask(paths, args, scheduler, jobs, progress)
    elif jobs == 1 or len(paths) <= 1:
        outcomes, engine = [], "serial"
        for i, p in enumerate(paths):
            outcomes.append(solve_task(p, *args))
            if progress:
                progress(i + 1, len(paths), p)
    else:
        outcomes, engine = _run_processes(paths, args, jobs, progress), f"{min(jobs, len(paths))} processes"
    return CampaignRun(tuple(outcomes), engine, time.perf_counter() - t0)


def _run_processes(paths: list[str], args: tuple, jobs: int, progress: Progress | None) -> list[Outcome]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # fork: a worker starts with dzc (and numpy, astropy) already imported; spawn re-imports for ~1 s
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    out: list[Outcome | None] = [None] * len(paths)
    with ProcessPoolExecutor(max_workers=min(jobs, len(paths)), mp_context=ctx) as pool:
        futures = {pool.submit(solve_task, p, *args): i for i, p in enumerate(paths)}
        for done, fut in enumerate(as_completed(futures), 1):
            i = futures[fut]
            out[i] = _result_or_failure(fut, paths[i])
            if progress:
                progress(done, len(paths), paths[i])
    return out  # type: ignore[return-value]


def _result_or_failure(fut, path: str) -> Outcome:
    """The future's outcome; a worker that died (killed, out of memory) is that cycle's failure."""
    try:
        return fut.result()
    except Exception as exc:
        return Outcome(path, None, f"{path}: worker failed ({exc.__class__.__name__}: {_first_line(exc)})", -1, 0)


def _run_dask(paths: list[str], args: tuple, scheduler: str, jobs: int,
              progress: Progress | None) -> tuple[list[Outcome], str]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:  # pragma: no cover - a dependency of dzc
        raise ValueError("--scheduler needs dask[distributed]: pip install 'dask[distributed]'") from None
    cluster = None
    try:
        if scheduler == "local":
            # loopback only, no dashboard: nothing listens beyond this machine
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, scheduler_port=0, silence_logs=40)
            client = Client(cluster)
            engine = f"dask LocalCluster ({jobs} workers)"
        else:
            try:
                client = Client(scheduler, timeout=10)
            except (OSError, TimeoutError) as exc:
                raise ValueError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({_first_line(exc)})") from None
            engine = f"dask {scheduler}"
        with client:
            futures = client.map(solve_task, paths, *[[a] * len(paths) for a in args], pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            out: list[Outcome | None] = [None] * len(paths)
            for done, fut in enumerate(as_completed(futures), 1):
                i = index[fut.key]
                out[i] = _result_or_failure(fut, paths[i])
                if progress:
                    progress(done, len(paths), paths[i])
        return out, engine  # type: ignore[return-value]
    finally:
        if cluster is not None:
            cluster.close()
