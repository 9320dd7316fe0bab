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
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

__all__ = ["CampaignRun", "Outcome", "comparable", "default_jobs", "run_cycles", "solve_document", "solve_task",
           "warm"]


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _manifest_document(path) -> dict:
    """A manifest file (JSON or TOML) as parsed, unchecked; ``{}`` when it cannot be read (the solve says why)."""
    try:
        text = Path(path).read_bytes()
        if Path(path).suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text.decode("utf-8"))
        else:
            doc = json.loads(text)
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _site_name(path: Path) -> str | None:
    """``site.name`` of a manifest file, None when it has none or cannot be read."""
    site = _manifest_document(path).get("site")
    name = site.get("name") if isinstance(site, dict) else None
    return name if isinstance(name, str) and name else None


def solve_document(path: str | os.PathLike, mode: str = "common", compare: bool = False,
                   keep_objects: bool = False, name: str | None = None):
    """Solve one manifest and return its JSON document (with ``site.name`` when the manifest has one).

    ``name`` is what the document's ``manifest`` says (default: ``path``). With ``keep_objects`` returns
    ``(cycle, result, manifest, doc)``: what writing the cycle's folder needs (not the catalog: each side
    has its own).
    """
    try:
        from .api import solve
    except ImportError:  # pragma: no cover - before the public API (issue 11)
        solve = None
    if solve is not None:
        sol = solve(Path(path), mode=mode, compare=compare)
        # its document itself, not a copy (``to_dict``: a JSON round trip, ~10 ms): the Solution ends here
        cycle, result, manifest, doc = sol.cycle, sol.result, sol.manifest, sol.document
    else:  # pragma: no cover
        from .cli import solve_manifest
        from .io.manifest import load_manifest

        manifest = load_manifest(Path(path))
        cycle, result, doc = solve_manifest(manifest, mode, compare=compare)
    doc["manifest"] = str(path if name is None else name)
    site_name = _site_name(Path(path))
    if site_name:
        doc.setdefault("site", {})["name"] = site_name
    return (cycle, result, manifest, doc) if keep_objects else doc


@dataclass(frozen=True)
class Outcome:
    """One cycle of a campaign: ``doc`` when solved, else ``error`` (one line); ``worker`` the process id
    that ran it and ``catalog_loads`` how many catalog loads that process had made by then; ``objects``
    ``(cycle, result, manifest)`` when asked for. When the worker also wrote the cycle's folder: ``inputs``
    (the cycle's input files), ``held`` (warnings of plots not drawn, as ``(message, category, filename,
    lineno)``) and ``write_error`` (one line) if the folder could not be written."""

    manifest: str
    doc: dict | None
    error: str | None
    worker: int
    catalog_loads: int
    objects: tuple | None = None
    inputs: tuple[str, ...] = ()
    held: tuple = ()
    write_error: str | None = None

    def __bool__(self) -> bool:
        return self.doc is not None

    def warnings(self) -> list:
        """``held`` as objects :func:`dzc.io.output.emit_warnings` takes."""
        return [HeldWarning(*h) for h in self.held]


HeldWarning = namedtuple("HeldWarning", "message category filename lineno")


def solve_task(path: str, mode: str = "common", compare: bool = False, keep_objects: bool = False,
               name: str | None = None, output: tuple | None = None) -> Outcome:
    """One cycle, never raising: the engines' task. Bad input and internal errors alike become ``error``;
    ``name`` is how the cycle is called in the outcome and its document (default: ``path``).

    ``output = (folder, label, report)``: also write the cycle's folder (:func:`dzc.io.output.write_cycle_folder`,
    with its report when ``report``) into ``folder``, a part of the run's staging folder, so that the
    reports are drawn in the workers too; ``label`` names the folder in a write error.
    """
    from .catalog import load_catalog
    from .errors import DzcError, SolveError

    objects, extra = None, {}
    try:
        cycle, result, manifest, doc = solve_document(path, mode, compare, True, name)
        objects = (cycle, result, manifest) if keep_objects else None
        error = None
    except Exception as exc:  # one cycle's failure (bad input, or a bug of ours): the others go on
        doc = None
        if isinstance(exc, DzcError) and not isinstance(exc, SolveError):  # the words of `dzc solve` of one
            error = _first_line(exc)
        else:
            what = _first_line(exc) if isinstance(exc, SolveError) else f"{exc.__class__.__name__}: {_first_line(exc)}"
            error = f"{name or path}: internal error: {what}"
    if doc is not None and output is not None:
        extra = _write_folder(output, cycle, result, manifest, doc)
    return Outcome(str(path if name is None else name), doc, error, os.getpid(), load_catalog.cache_info().misses,
                   objects, **extra)


def _write_folder(output: tuple, cycle, result, manifest, doc: dict) -> dict:
    from .io.errors import OutputError
    from .io.output import write_cycle_folder

    folder, label, report = output
    inputs = tuple(str(p) for p in [manifest.path] + [e.stars_path or e.image_path for e in manifest.frames]
                   if p is not None)
    try:
        held = write_cycle_folder(Path(folder), cycle, result, doc, doc.get("station"), report=report)
    except OutputError as exc:
        return {"inputs": inputs, "write_error": _first_line(exc)}
    except OSError as exc:
        return {"inputs": inputs, "write_error": f"{label}: cannot write the output ({exc.strerror or exc})"}
    return {"inputs": inputs, "held": tuple((str(w.message), w.category, w.filename, w.lineno) for w in held)}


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
               compare: bool = False, progress: Progress | None = None, outputs: list | None = None,
               connect_timeout_s: float = 10.0) -> CampaignRun:
    """Solve every manifest of ``paths``; see the module's docstring for the engines.

    Parameters
    ----------
    jobs : int, optional
        Worker processes (default: the cores of this machine); with ``scheduler="local"`` the cluster's workers.
    scheduler : str, optional
        ``"local"`` or the address of a Dask scheduler (``tcp://127.0.0.1:8786``).
    progress : callable, optional
        ``progress(done, total, manifest)`` after each cycle, in completion order.
    outputs : list, optional
        Per path ``(folder, label, report)`` or None: the worker writes the cycle's folder (see :func:`solve_task`).
    connect_timeout_s : float
        How long to try reaching a ``scheduler`` address.
    """
    names = [str(p) for p in paths]
    paths = [str(Path(p).absolute()) for p in paths]  # workers may run in another folder
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    args = (mode, compare, False)  # the cycle objects stay in the workers (``outputs`` writes their folders)
    outputs = list(outputs) if outputs is not None else [None] * len(paths)
    t0 = time.perf_counter()
    if scheduler:
        outcomes, engine = _run_dask(paths, names, outputs, args, scheduler, jobs, progress, connect_timeout_s)
    elif jobs == 1 or len(paths) <= 1:
        outcomes, engine = [], "serial"
        for i, (p, n, o) in enumerate(zip(paths, names, outputs)):
            outcomes.append(solve_task(p, *args, n, o))
            if progress:
                progress(i + 1, len(paths), n)
    else:
        outcomes = _run_processes(paths, names, outputs, args, jobs, progress)
        engine = f"{min(jobs, len(paths))} processes"
    return CampaignRun(tuple(outcomes), engine, time.perf_counter() - t0)


def _catalog_name(path: str, doc: dict | None = None) -> str:
    """The catalog a manifest names (``doc``: the manifest already parsed)."""
    from .catalog import resolve_catalog  # a catalog file's path, as the manifest makes it absolute

    name = (_manifest_document(path) if doc is None else doc).get("catalog", "hip2")
    return resolve_catalog(name, os.path.dirname(os.path.abspath(path))) if isinstance(name, str) else "hip2"


def _names_images(doc: dict) -> bool:
    """Whether a manifest's frames name images (else star lists, or it cannot be read)."""
    frames = doc.get("frames")
    return isinstance(frames, list) and any(isinstance(f, dict) and "image" in f for f in frames)


def warm(paths, catalogs=()) -> float:
    """Pay the one-time costs of a first cycle in this process: dzc's modules (the layers a solve imports
    when it first runs, the detector too when a manifest names images), the manifest schema's validator,
    the Earth orientation tables (:mod:`dzc.eop`: milliseconds from its binary cache, ~1 s the first time,
    when astropy parses them) and the catalogs the manifests name; returns the seconds it took.

    Forked workers inherit all of it, so a campaign loads each catalog once, not once per cycle or worker,
    and no worker repeats the imports (~0.1-0.3 s each) of its first cycle; ``catalogs`` names more to load.
    A catalog or table that cannot be loaded is left for the cycles to report.
    """
    t0 = time.perf_counter()
    from . import api, cli, cycle, positioning  # noqa: F401
    from .astrometry import instant_from_iso
    from .catalog import load_catalog
    from .io import load, results  # noqa: F401
    from .io.schema import check_unknown_keys

    check_unknown_keys("<warm>", {})  # builds the validator (imports jsonschema)
    docs = {p: _manifest_document(p) for p in paths}  # each manifest parsed once
    if any(_names_images(d) for d in docs.values()):
        from .detection import detect  # noqa: F401
        from .io import fits  # noqa: F401
    instant_from_iso("2025-01-01T00:00:00")
    for name in sorted({_catalog_name(p, d) for p, d in docs.items()} | set(catalogs)):
        try:
            load_catalog(name)
        except Exception:  # a missing or unknown catalog: each cycle says so itself
            pass
    return time.perf_counter() - t0


def _share_cores(n_jobs: int) -> None:
    """In a campaign worker: its cycles' images are detected on its share of the cores (``jobs``
    workers that each forked one detection worker per core would run jobs x cores processes), unless
    ``$DZC_DETECT_WORKERS`` says otherwise."""
    from .io.load import WORKERS_ENV

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    os.environ.setdefault(WORKERS_ENV, str(max(1, cores // max(1, n_jobs))))


def _run_processes(paths: list[str], names: list[str], outputs: list, args: tuple, jobs: int,
                   progress: Progress | None) -> list[Outcome]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    warm(paths)  # once here, inherited by the forked workers

    # fork: a worker starts with dzc (and numpy, astropy) already imported; spawn re-imports for ~1 s
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    out: list[Outcome | None] = [None] * len(paths)
    n_workers = min(jobs, len(paths))
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_share_cores,
                             initargs=(n_workers,)) as pool:
        futures = {pool.submit(solve_task, p, *args, n, o): i for i, (p, n, o) in enumerate(zip(paths, names, outputs))}
        for done, fut in enumerate(as_completed(futures), 1):
            i = futures[fut]
            out[i] = _result_or_failure(fut, names[i])
            if progress:
                progress(done, len(paths), names[i])
    return out  # type: ignore[return-value]


def local_cluster(n_workers: int):
    """A Dask ``LocalCluster`` for ``--scheduler local``: one thread per worker process, everything on
    127.0.0.1 (scheduler, workers, the status page on a free port), no statistical profiler in the
    workers (it samples the task thread every 10 ms) and no ``MALLOC_TRIM_THRESHOLD_`` (Dask's default
    65536 hands freed memory back to the system at once, so every large array of the next cycle faults
    its pages in again: ~5 % of a cycle's CPU here). The BLAS thread limits Dask sets are kept."""
    import dask
    from dask.distributed import LocalCluster

    environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
               if k != "MALLOC_TRIM_THRESHOLD_"}
    settings = {"distributed.worker.profile.enabled": False, "distributed.nanny.pre-spawn-environ": environ}
    with dask.config.set(settings):  # the nannies pass them to the workers they start
        return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address="127.0.0.1:0", scheduler_port=0, silence_logs=40)


TASKS_PER_WORKER = 4


def _batches(n: int, n_workers: int) -> list[list[int]]:
    """Cycle indices in consecutive batches, about :data:`TASKS_PER_WORKER` per worker thread: one Dask task
    costs a few milliseconds of scheduling and transfer (more while the workers hold every core), so a
    task carries several cycles, yet enough tasks remain for the scheduler to balance the workers."""
    size = max(1, -(-n // (TASKS_PER_WORKER * max(1, n_workers))))
    return [list(range(k, min(n, k + size))) for k in range(0, n, size)]


def solve_batch(items: list[tuple]) -> list[Outcome]:
    """:func:`solve_task` of each ``(path, mode, compare, keep_objects, name, output)``: one Dask task."""
    return [solve_task(*item) for item in items]


def _batch_or_failures(fut, names: list[str]) -> list[Outcome]:
    """The batch's outcomes; a worker that died (killed, out of memory) fails each of its cycles."""
    try:
        return fut.result()
    except Exception as exc:
        return [_worker_failure(name, exc) for name in names]


def _result_or_failure(fut, path: str) -> Outcome:
    """The future's outcome; a worker that died (killed, out of memory) is that cycle's failure."""
    try:
        return fut.result()
    except Exception as exc:
        return _worker_failure(path, exc)


def _worker_failure(name: str, exc: BaseException) -> Outcome:
    return Outcome(name, None, f"{name}: worker failed ({exc.__class__.__name__}: {_first_line(exc)})", -1, 0)


def _run_dask(paths: list[str], names: list[str], outputs: list, args: tuple, scheduler: str, jobs: int,
              progress: Progress | None, connect_timeout_s: float = 10.0) -> tuple[list[Outcome], str]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - a dependency of dzc
        raise ValueError("--scheduler needs dask[distributed]: pip install 'dask[distributed]'") from None
    cluster = None
    try:
        if scheduler == "local":
            # loopback only: scheduler, workers and the HTTP status server (a free port) listen on 127.0.0.1
            cluster = local_cluster(jobs)
            client = Client(cluster)
            engine = f"dask LocalCluster ({jobs} workers)"
        else:
            try:
                client = Client(scheduler, timeout=connect_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise ValueError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({_first_line(exc)})") from None
            engine = f"dask {scheduler}"
        with client:
            batches = _batches(len(paths), sum(client.nthreads().values()) or jobs)
            futures = [client.submit(solve_batch, [(paths[i], *args, names[i], outputs[i]) for i in batch], pure=False)
                       for batch in batches]
            index = {f.key: k for k, f in enumerate(futures)}
            out: list[Outcome | None] = [None] * len(paths)
            done = 0
            for fut in as_completed(futures):
                batch = batches[index[fut.key]]
                for i, outcome in zip(batch, _batch_or_failures(fut, [names[i] for i in batch])):
                    out[i] = outcome
                    done += 1
                    if progress:
                        progress(done, len(paths), names[i])
        return out, engine  # type: ignore[return-value]
    finally:
        if cluster is not None:
            cluster.close()


def comparable(doc):
    """``doc`` without its timings (keys ending in ``_ms``): what must be identical whatever the engine."""
    if isinstance(doc, dict):
        return {k: comparable(v) for k, v in doc.items() if not k.endswith("_ms")}
    if isinstance(doc, list):
        return [comparable(v) for v in doc]
    return doc


def cli_run(args, paths, outputs: list | None = None) -> CampaignRun:
    """``dzc solve`` of several manifests: :func:`run_cycles` with ``--jobs`` / ``--scheduler``, a progress bar
    of cycles solved (none with ``--quiet``); ``outputs`` as :func:`run_cycles` takes them (``--out``)."""
    from .progress import Progress

    bar = Progress(len(paths), "cycles", enabled=False if args.quiet else None)
    try:
        return run_cycles(paths, jobs=getattr(args, "jobs", None), scheduler=getattr(args, "scheduler", None),
                          mode=args.mode, compare=bool(args.out), outputs=outputs,
                          progress=lambda done, total, name: bar.advance(Path(name).parent.name or name))
    finally:
        bar.close()


def write_night_outputs(parent: Path, docs: list[dict], nights, folder_names: dict[str, str]) -> Path:
    """The campaign folder under ``parent``, beside the cycles' folders: ``campaign/`` (``campaign-2/`` ... when a
    cycle's folder has that name): pages, plots, tables. ``folder_names`` maps a document's ``manifest`` to its
    cycle folder's name (for the links). Returns the campaign's ``report.html``."""
    from .report.night import write_campaign

    taken = {n.casefold() for n in folder_names.values()}
    name, k = "campaign", 1
    while name.casefold() in taken:
        k += 1
        name = f"campaign-{k}"
    links = {d["manifest"]: parent / folder_names[d["manifest"]] / "report.html"
             for d in docs if d["manifest"] in folder_names}
    return write_campaign(parent / name, nights, links)
