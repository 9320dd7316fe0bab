"""The figures of a cycle report: which ones a report level draws, and drawing them.

Levels (``dzc solve --report LEVEL``):

- ``none``: no report (``--no-report``);
- ``summary`` (the default of ``dzc solve --out``): report.html with every table, the station figure
  and the refit residuals of all frames (``station.png``, ``residuals.png``), no per-frame figures;
- ``full`` (``dzc report DIR``): also each frame's detections (``frame_NN.png``) and common stars
  (``common_NN.png``).

Per-frame figures are drawn with one painter per figure type (:mod:`dzc.report.figures`), and
with ``jobs`` > 1 in that many processes: forked (nothing is imported again), only from a
single-threaded, non-daemonic process (not inside a campaign's workers, which draw their cycles
in parallel already) and only while the machine has idle cores (load average), dying with the caller.  The figure types are shared out by their expected
cost, whole (a process builds the painters of its own types only); the calling process draws
one share.  matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

import os
from pathlib import Path

from ._geometry import camera_size, residual_frames

__all__ = ["LEVELS", "PLOTS_DIR", "draw_figures", "figure_tasks", "resolve_level"]

LEVELS = ("none", "summary", "full")
PLOTS_DIR = "plots"
#: Relative cost of each figure (CPU time measured on the simulated 16-frame cycle), to share them out.
COST = {"frame": 1.0, "common": 1.1, "residuals": 9.0, "station": 5.0}
#: Fewer per-frame figures than this are drawn in one process (a fork and a second set of painters cost more).
MIN_PARALLEL = 8


def resolve_level(level, n_cycles: int = 1) -> str:
    """The report level: ``level`` if given (True means ``full``, False/None ``none``), else ``auto``:
    ``summary``, for one cycle (``n_cycles``) as for several, as ``dzc solve --out`` draws by default: the
    per-frame figures are most of a report's cost and are drawn on demand (``full``, ``dzc report DIR``)."""
    if level is True:
        return "full"
    if level is False or level is None:
        return "none"
    if level == "auto":
        return "summary"
    if level not in LEVELS:
        raise ValueError(f"report level {level!r}: expected one of {', '.join(LEVELS)} or auto")
    return level


def frame_label(fr: dict, i: int) -> str:
    """The frame's part of its figure names: its position as two digits, else a safe excerpt."""
    pos = fr.get("position")
    if isinstance(pos, int) and not isinstance(pos, bool):
        return f"{pos:02d}"
    s = "".join(ch for ch in str(pos) if ch.isalnum() or ch in "-_")[:20]
    return s or f"idx{i:02d}"


def figure_tasks(doc: dict, level: str = "full") -> list[tuple]:
    """The figures ``level`` draws for ``doc``: ``(key, kind, frame index or None, file name)`` each."""
    tasks: list[tuple] = []
    if level == "full":
        for i, fr in enumerate(doc.get("frames") or []):
            lab = frame_label(fr, i)
            tasks.append((("frame", lab), "frame", i, f"frame_{lab}.png"))
            if fr.get("common_stars"):
                tasks.append((("common", lab), "common", i, f"common_{lab}.png"))
    if level in ("summary", "full"):
        if residual_frames(doc):
            tasks.append(("residuals", "residuals", None, "residuals.png"))
        if isinstance(doc.get("station"), dict):
            tasks.append(("station", "station", None, "station.png"))
    return tasks


def _draw_share(doc: dict, pdir: str, tasks: list[tuple], strict_io: bool) -> tuple[dict, dict, list]:
    """Draw ``tasks`` into ``pdir``: (figures drawn, problems, names of the failed files).

    A figure that fails is a problem of its own (the painter is built anew for the next one); with
    ``strict_io`` a write failure (``OSError``) is raised instead, as the caller wants no folder then.
    """
    from . import plots as P
    from .figures import CommonPainter, FramePainter

    camera = camera_size(doc)
    frames = doc.get("frames") or []
    builders = {"frame": FramePainter, "common": CommonPainter}
    painters: dict = {}  # one per figure type, built at its first figure
    figs, problems, failed = {}, {}, []
    for key, kind, idx, name in tasks:
        path = Path(pdir) / name
        try:
            if kind in builders:
                if kind not in painters:
                    painters[kind] = builders[kind](camera)
                painters[kind].draw(frames[idx], path)
            elif kind == "residuals":
                P.plot_residuals(doc, path)
            else:
                P.plot_station(doc, path)
            figs[key] = f"{PLOTS_DIR}/{name}"
        except Exception as exc:  # one bad plot must not cost the whole report
            if strict_io and isinstance(exc, OSError):
                raise
            painters.pop(kind, None)  # a half-drawn figure is not reused
            problems[key] = f"{type(exc).__name__}: {exc}"
            failed.append((name, str(exc)))
    return figs, problems, failed


def _shares(tasks: list[tuple], n: int) -> list[list[tuple]]:
    """``tasks`` in ``n`` shares of about equal cost, each figure type whole in one share (a process builds
    the painters of its own types only): the costliest type first, each to the lightest share."""
    kinds: dict[str, list[tuple]] = {}
    for t in tasks:
        kinds.setdefault(t[1], []).append(t)
    shares: list[list[tuple]] = [[] for _ in range(n)]
    load = [0.0] * n
    for group in sorted(kinds.values(), key=lambda g: -COST[g[0][1]] * len(g)):
        k = load.index(min(load))
        shares[k] += group
        load[k] += COST[group[0][1]] * len(group)
    return [s for s in shares if s]


def _can_fork() -> bool:
    """Fork only where it is safe: a single-threaded, non-daemonic process on a system that forks."""
    import multiprocessing as mp
    import threading

    return ("fork" in mp.get_all_start_methods() and not mp.current_process().daemon
            and threading.active_count() == 1)


def _idle_cores(cores: int) -> bool:
    """Whether a second process would find a core: the 1-minute load average (this run counts about 1)
    below ``cores - 0.5``. On a busy machine a fork only adds its own cost."""
    try:
        return os.getloadavg()[0] < cores - 0.5
    except OSError:
        return True


def _die_with_parent(parent: int) -> None:
    """In a drawing process: end when the caller ends (Linux ``PR_SET_PDEATHSIG``), so that a killed run
    leaves no process writing into its staging folder or holding its output folder's lock."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, 9, 0, 0, 0)  # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the caller ended before the line above
        os._exit(1)


def _draw_parallel(doc: dict, pdir: str, shares: list[list[tuple]], strict_io: bool) -> list[tuple]:
    """The first share drawn here, the others in forked processes; a share whose process died is drawn here."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    import gc

    mine, *theirs = shares
    gc.freeze()  # the caller's objects out of the collector's reach: the children do not copy their pages
    try:
        with ProcessPoolExecutor(max_workers=len(theirs), mp_context=mp.get_context("fork"),
                                 initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(_draw_share, doc, pdir, share, strict_io) for share in theirs]
            results = [_draw_share(doc, pdir, mine, strict_io)]
            for fut, share in zip(futures, theirs):
                try:
                    results.append(fut.result())
                except BrokenProcessPool:
                    results.append(_draw_share(doc, pdir, share, strict_io))
    finally:
        gc.unfreeze()
    return results


def draw_figures(doc: dict, out_dir, level: str = "full", *, strict_io: bool = False,
                 jobs: int = 1) -> tuple[dict, dict, list]:
    """Draw the figures of ``level`` into ``out_dir/plots/``: (figures drawn: key -> relative path,
    problems: key -> reason, failed: (file name, reason) per figure that could not be drawn)."""
    tasks = figure_tasks(doc, level)
    if not tasks:
        return {}, {}, []
    pdir = Path(out_dir) / PLOTS_DIR
    pdir.mkdir(parents=True, exist_ok=True)
    per_frame = sum(t[1] in ("frame", "common") for t in tasks)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    jobs = max(1, min(int(jobs), cores))
    if jobs == 1 or per_frame < MIN_PARALLEL or not _can_fork() or not _idle_cores(cores):
        return _draw_share(doc, str(pdir), tasks, strict_io)
    figs, problems, failed = {}, {}, []
    for f, p, x in _draw_parallel(doc, str(pdir), _shares(tasks, jobs), strict_io):
        figs.update(f)
        problems.update(p)
        failed += x
    return figs, problems, failed
