"""Many inputs at once: ``estimate flex|markers INPUT [INPUT ...] --out-dir DIR`` (SPEC section 6).

Each input (a dataset folder or a video) gives ``DIR/<name>.csv`` with its ``.meta.json``, with
exactly the values a one-by-one run gives. The work is cut into tasks that keep that true:

- a per-frame flexible-arm method gets chunks of frames, as even as can be (a video by frame
  ranges, read on the worker from the file, never shipped as pixels; at most
  :data:`VIDEO_TASKS` of them);
- a temporal method (``track``) and every serial-arm method (each frame starts from the previous
  one, and the static base is fitted to the whole sequence) get one whole input per task.

Tasks run here, one after the other (no scheduler), or on a Dask cluster: a local one of
``workers`` processes (:func:`local_cluster`), or a running ``dask scheduler`` at ``scheduler``. Dask re-runs the tasks
of a worker that is lost, and the tasks are pure functions of their input, so a lost worker
loses no frame and changes no value. Each worker builds an estimator once per (method, scene,
options) and reuses it (:func:`_estimator`, the last :data:`ESTIMATORS_KEPT` of them); the
client imports no estimator's code: the workers say which methods are temporal (:class:`_Methods`),
importing what their first tasks need while the client reads the inputs' frame lists. The
client keeps at most a window of tasks in flight and writes each input's rows in order as they
arrive, so its memory does not grow with the number of frames.

An input that cannot be read becomes its own failed output (a CSV with the header only and the
reason in its ``.meta.json``); the batch goes on.
"""

from __future__ import annotations

import datetime as _dt
import gc
import hashlib
import io
import json
import os
import pickle
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from itertools import pairwise
from pathlib import Path

from ._version import __version__
from .errors import InputError, UsageError

__all__ = ["BatchReport", "Job", "local_cluster", "plan_job", "run_batch", "run_task"]

#: frames per task of a per-frame method (a task of a cold fit lasts about a second)
CHUNK_FRAMES = 25
#: tasks per video at most: a task decodes (grabs) every frame before its range, so a video of
#: ``n`` frames in ``k`` tasks grabs about ``n (k - 1) / 2`` frames more than one read through
#: (a 640x480 grab costs 0.4-0.5 ms of CPU, a fit ~40 ms: 8 tasks add ~4 %)
VIDEO_TASKS = 8
#: Dask settings of :func:`local_cluster`: no statistical profiler in the workers (it samples
#: every 10 ms), the event loops' tick and system monitor at 1 s and 2 s (20 ms and 0.5 s by
#: default). Idle, they cut the workers' CPU from ~19 to ~5 ms per second and the client's
#: (scheduler, nannies) from ~28 to ~12; over a fit batch, the CPU of the whole cluster by ~15 %.
#: The memory monitors (a worker's and its nanny's, the nanny ending a worker above 95 % of its
#: limit) every second, not every 100 ms: idle, the workers' CPU 5.7 -> 2.5 ms per second, the
#: client's 13 -> 6.
#: And a worker holds only the task it runs (worker saturation 1.0; Dask's 1.1 gives a
#: one-thread worker a second one to wait behind the first): at the end no task waits on a busy
#: worker while the other idles (a fit batch's tail, 8 x 40 frames at load 14: 0.34 -> 0.07 s).
QUIET_DASK = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.worker-saturation": 1.0,
}


@dataclass(frozen=True)
class Job:
    """One input of a batch.

    Parameters
    ----------
    kind : {"flex", "markers"}
    path : str
        A dataset folder, or (flexible arm) a video file.
    method : str
        A registered estimator of that kind.
    options : dict
        The estimator's options.
    scene : str, optional
        ``scene.yaml`` to use (flexible arm; needed for a video).
    """

    kind: str
    path: str
    method: str
    options: dict = field(default_factory=dict)
    scene: str | None = None

    @property
    def name(self) -> str:
        """The output's stem: a folder's name or a video's stem."""
        p = Path(self.path.rstrip("/"))
        return p.stem if p.is_file() else p.name


@dataclass(frozen=True)
class Task:
    """Frames ``start`` to ``stop`` (end exclusive) of input ``job``; ``stop`` None: to the end."""

    job: int
    start: int
    stop: int | None
    n_frames: int  # for progress; 0 when unknown


@dataclass
class BatchReport:
    """What a batch did: the outputs written and the inputs that failed, with reasons."""

    outputs: list[Path] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    frames: int = 0


# --------------------------------------------------------------------------- the work


@contextmanager
def _setting_up():
    """Python's cycle collector paused over a set-up (imports, an estimator's build).

    Importing an estimator's code grows the heap several times over (a fit's, with numba,
    casadi, skan with pandas and networkx: from ~50 to ~200 thousand objects), and each growth
    by a quarter set off a full collection that found next to nothing: three of them, ~0.2 s of
    a fit build's 0.85 s of CPU. What survives a set-up is long-lived; it goes straight to the
    oldest generation (``gc.freeze`` then ``gc.unfreeze``), collectable as before, without the
    young generations' passes over it. Nothing changes where the collector is off already.
    """
    if not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        gc.unfreeze()
        gc.enable()


def _temporal(kind: str, method: str) -> bool:
    """Whether ``method`` estimates a whole sequence at once; imports its estimator's code."""
    from .estimators import get_flex, get_markers

    with _setting_up():
        if kind == "markers":
            get_markers(method)
            return True
        return bool(get_flex(method).temporal)


def _check_method(kind: str, method: str) -> None:
    """An unknown method is bad usage (:class:`~poseflex_classic.errors.OptionError` naming the
    known ones), found without importing any estimator's code."""
    from .estimators import available, get_flex, get_markers

    if method not in available(kind):
        (get_markers if kind == "markers" else get_flex)(method)


def _flex_source(job: Job):
    from .flex.io.dataset import FlexDataset
    from .flex.io.video import VideoSource, is_video
    from .flex.model.scene import read_scene

    scene = read_scene(job.scene) if job.scene else None
    if is_video(job.path):
        if scene is None:
            raise InputError(f"{job.path}: a video needs --scene (the camera and arm)")
        return VideoSource(job.path, scene), scene
    ds = FlexDataset(job.path)
    return ds, scene or ds.scene


def plan_job(index: int, job: Job, *, chunk: int = CHUNK_FRAMES, temporal: bool | None = None) -> list[Task]:
    """The tasks of one input (reads only its frame list, not its frames).

    ``temporal`` (None: ask the method, importing its code) says whether the method needs the
    whole input in one task.

    Raises
    ------
    InputError
        If the input cannot be read (its own failed output, not the batch's end).
    """
    _check_method(job.kind, job.method)
    n, video = _count(job)
    if temporal is None:
        temporal = _temporal(job.kind, job.method)
    return _cut(index, n, video, temporal, chunk)


def _count(job: Job) -> tuple[int, bool]:
    """The input's number of frames, and whether it is a video (reads its frame list)."""
    if job.kind == "markers":
        from .markers.dataset import iter_frames

        names, _ = iter_frames(job.path)
        return len(names), False
    from .flex.io.dataset import FlexDataset

    source, _ = _flex_source(job)
    return len(source), not isinstance(source, FlexDataset)


def _cut(index: int, n: int, video: bool, whole: bool, chunk: int) -> list[Task]:
    """Tasks of at most ``chunk`` frames, as even as can be (none a small rest); one task for a
    temporal method (``whole``) or an empty input."""
    if whole or n <= 0:
        return [Task(index, 0, None, max(n, 0))]
    k = -(-n // chunk)
    if video:
        k = min(k, VIDEO_TASKS)  # a video's task reads from its start: few tasks, not n**2 reads
    cuts = [round(i * n / k) for i in range(k + 1)]
    return [Task(index, a, b, b - a) for a, b in pairwise(cuts)]


class _Keyed:
    """A scene (or robot) that hashes and compares by the hash of its contents.

    Tasks unpickle their own copy of a scene, so the estimator cache (:func:`_estimator`) is
    keyed by content, not identity; it holds the scene only as long as it holds its estimator.
    """

    __slots__ = ("key", "obj")

    def __init__(self, obj) -> None:
        self.obj = obj
        self.key = hashlib.sha256(pickle.dumps(obj)).hexdigest()

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, _Keyed) and other.key == self.key


#: estimators kept per process (with their scenes); the least recently used is dropped first
ESTIMATORS_KEPT = 4


@lru_cache(maxsize=ESTIMATORS_KEPT)
def _estimator(kind: str, method: str, options_json: str, scene: _Keyed):
    """One estimator per (method, options, scene) in this process, built on first use."""
    from .estimators import get_markers, make_flex

    options = json.loads(options_json)
    with _setting_up():
        if kind == "markers":
            return get_markers(method)(scene.obj, **options)
        return make_flex(method, scene.obj, **options)


def _build(job: Job, scene):
    """This worker's estimator of ``job`` for ``scene`` (a scene or, for markers, a robot)."""
    return _estimator(job.kind, job.method, json.dumps(job.options, sort_keys=True), _Keyed(scene))


_MALLOC_DONE = False
#: glibc's mallopt parameters and the values its dynamic thresholds reach (malloc/malloc.c)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_MAX, _TRIM_MAX = 32 * 2**20, 64 * 2**20


def _untrim_malloc() -> bool:
    """Undo a Dask worker's ``MALLOC_TRIM_THRESHOLD_`` in this process (glibc); True if done.

    Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (to give freed memory
    back to the system). Setting any malloc threshold turns off glibc's dynamic ones, so every
    array above 128 KiB is then a fresh ``mmap`` and every free an ``munmap``: the fit paid about
    40 % more CPU time for it (2 million page faults instead of 57 thousand over 320 frames,
    docs/batch_bench.txt), which was most of what two workers lost against one process. Here the
    two thresholds are set where the dynamic ones end up (32 MiB for ``mmap``, twice that for
    trimming). Nothing changes without that variable, off glibc, or on a second call.
    """
    global _MALLOC_DONE
    if _MALLOC_DONE:
        return False
    _MALLOC_DONE = True
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return False
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_MAX))


def run_task(job: Job, task: Task) -> tuple[str, str]:
    """Estimate one task's frames; returns ``(header, rows)`` of the SPEC CSV (text).

    Runs on a worker, on one BLAS thread as every estimation run does
    (:mod:`poseflex_classic._threads`), with glibc's own malloc thresholds
    (:func:`_untrim_malloc`). A frame that fails is a row with its status; only an input that
    cannot be read raises (:class:`~poseflex_classic.errors.InputError`).
    """
    from ._threads import one_thread

    _untrim_malloc()
    with one_thread():
        return _run_task(job, task)


def _run_task(job: Job, task: Task) -> tuple[str, str]:
    if job.kind == "markers":
        from .markers.dataset import iter_frames, write_estimate_csv
        from .markers.robot import read_robot

        robot = read_robot(Path(job.path))
        names, frames = iter_frames(job.path)
        est = _build(job, robot)
        results = list(est.estimate_sequence(frames))
        buf = io.StringIO()
        write_estimate_csv(buf, names, results, robot.n_joints)
        return _split(buf.getvalue())
    from .flex.io.dataset import FlexDataset, write_pose_csv

    source, scene = _flex_source(job)
    est = _build(job, scene)
    if isinstance(source, FlexDataset):
        names = source.frames[task.start : task.stop]
        frames = (source.frame(n) for n in names)
    else:
        frames = source.frames(task.start, task.stop)
    results = list(est.estimate_sequence(frames))
    if not isinstance(source, FlexDataset):
        names = source.names
    if len(results) != len(names):  # an estimator must never drop a frame
        raise RuntimeError(f"{job.method} returned {len(results)} results for {len(names)} frames")
    return _split(write_pose_csv(None, names, results, n_segments=scene.arm.n_segments, estimate=True))


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _split(text: str) -> tuple[str, str]:
    header, _, rows = text.partition("\n")
    return header + "\n", rows


# --------------------------------------------------------------------------- the client


def local_cluster(workers: int):
    """A local Dask cluster of ``workers`` one-thread processes, as ``--workers N`` starts.

    No dashboard; the scheduler's HTTP server on a free loopback port (another cluster on the
    machine may hold Dask's default 8787); :data:`QUIET_DASK` for the scheduler, the nannies
    and the workers, also a worker restarted after a loss (each nanny gets its own deep copy of
    the settings: it keeps only a shallow one of Dask's, which the end of
    ``dask.config.set`` would take back). Close it after use.
    """
    import copy

    import dask
    from distributed import LocalCluster

    with dask.config.set(QUIET_DASK):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
            config=copy.deepcopy(dask.config.config),
        )


class _Writer:
    """Writes one input's chunks in order as they arrive; holds only the chunks that are early."""

    def __init__(self, path: Path, n_tasks: int, meta: dict) -> None:
        self.path, self.n_tasks, self.meta = path, n_tasks, meta
        self.next = 0
        self.pending: dict[int, tuple[str, str]] = {}
        self.fh = None

    def add(self, k: int, header: str, rows: str) -> bool:
        """Chunk ``k``; True once every chunk is written."""
        self.pending[k] = (header, rows)
        while self.next in self.pending:
            header, rows = self.pending.pop(self.next)
            if self.fh is None:
                self.fh = open(self.path, "w", newline="")
                self.fh.write(header)
            self.fh.write(rows)
            self.next += 1
        if self.next == self.n_tasks:
            self.close()
            return True
        return False

    def close(self, error: str | None = None) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None
        meta = dict(self.meta)
        if error is not None:
            meta["error"] = error
            if not self.path.exists():
                self.path.write_text("")
        Path(str(self.path) + ".meta.json").write_text(json.dumps(meta, indent=2) + "\n")


def _meta(job: Job, command: str | None) -> dict:
    return {
        "tool": f"poseflex-classic {__version__}",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": command,
        **{k: v for k, v in asdict(job).items() if k != "options"},
        **job.options,
    }


def run_batch(
    jobs: Sequence[Job],
    out_dir,
    *,
    client=None,
    chunk: int = CHUNK_FRAMES,
    window: int | None = None,
    progress: bool = False,
    command: str | None = None,
    on_result: Callable[[int], None] | None = None,
) -> BatchReport:
    """Estimate every input; ``DIR/<name>.csv`` and ``.meta.json`` per input.

    Parameters
    ----------
    jobs : sequence of Job
        Inputs; their names (:attr:`Job.name`) must differ.
    out_dir : str or Path
    client : dask.distributed.Client, optional
        Where to run the tasks; None runs them here, one after the other.
    chunk : int
        Frames per task of a per-frame method.
    window : int, optional
        Tasks in flight at once (default: 4 per worker thread).
    on_result : callable, optional
        Called with the number of tasks done after each one (tests use it to kill a worker).

    Returns
    -------
    BatchReport
    """
    from tqdm import tqdm

    names = [j.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UsageError(f"inputs share an output name: {', '.join(dup)} (rename a folder or video)")
    if chunk < 1:
        raise UsageError(f"chunk must be >= 1, got {chunk}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for job in jobs:
        _check_method(job.kind, job.method)
    methods = _Methods(jobs, client)  # with a cluster, its workers import the methods' code now
    report = BatchReport()
    counts: dict[int, tuple[int, bool]] = {}
    for i, job in enumerate(jobs):
        try:
            counts[i] = _count(job)
        except (InputError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
            report.failed[job.path] = _reason(exc)
            _Writer(out / f"{job.name}.csv", 0, _meta(job, command)).close(error=report.failed[job.path])
    writers: dict[int, _Writer] = {}
    tasks: list[tuple[int, Task]] = []
    for i, (n, video) in counts.items():
        job = jobs[i]
        plan = _cut(i, n, video, methods.temporal(job.kind, job.method), chunk)
        writers[i] = _Writer(out / f"{job.name}.csv", len(plan), _meta(job, command))
        tasks += [(k, t) for k, t in enumerate(plan)]
    total = sum(t.n_frames for _, t in tasks)
    bar = tqdm(total=total, desc="estimate", unit="frame", disable=not progress)
    done = 0

    def finish(k: int, task: Task, value=None, error: str | None = None) -> None:
        nonlocal done
        w = writers.get(task.job)
        if w is None:  # the input failed already
            pass
        elif error is not None:
            report.failed[jobs[task.job].path] = error
            w.close(error=error)
            del writers[task.job]
        elif w.add(k, *value):
            del writers[task.job]
        bar.update(task.n_frames)
        report.frames += task.n_frames
        done += 1
        if on_result is not None:
            on_result(done)

    try:
        if client is None:
            for k, task in tasks:
                try:
                    value = run_task(jobs[task.job], task)
                except Exception as exc:  # this input's failure, not the batch's end
                    finish(k, task, error=_reason(exc))
                    continue
                finish(k, task, value)
        else:
            _run_on(client, jobs, tasks, finish, window)
    finally:
        bar.close()
        for w in writers.values():
            w.close(error="interrupted")
    report.outputs = [out / f"{j.name}.csv" for j in jobs]
    return report


class _Methods:
    """Whether each method of a batch is temporal (:func:`_temporal`).

    Without a client the answer comes from here (the estimators' code is imported now, which
    the tasks here need anyway). With a Dask client it comes from the workers: each is sent a
    task that imports the methods' code, the set-up its first task needs anyway, while the
    client reads the inputs' frame lists; the client imports none of it (a fit's code took
    the client 0.24-0.28 s of CPU, all of it before the first task left, the workers idle).
    """

    def __init__(self, jobs: Sequence[Job], client=None) -> None:
        self.known: dict[tuple[str, str], bool] = {}
        self.asked: dict[tuple[str, str], list] = {}
        if client is None:
            return
        workers = list(client.nthreads())
        for key in dict.fromkeys((j.kind, j.method) for j in jobs):
            where = [{"workers": [w], "allow_other_workers": True} for w in workers] or [{}]
            self.asked[key] = [client.submit(_temporal, *key, pure=False, **w) for w in where]

    def temporal(self, kind: str, method: str) -> bool:
        key = (kind, method)
        if key not in self.known:
            asked = self.asked.get(key)
            if asked:
                from distributed import wait

                done, _ = wait(asked, return_when="FIRST_COMPLETED")
                self.known[key] = bool(next(iter(done)).result())  # a worker's error raises here
            else:
                self.known[key] = _temporal(kind, method)
        return self.known[key]


def _run_on(client, jobs, tasks, finish, window) -> None:
    """Submit the tasks to a Dask client, at most ``window`` in flight, in input order."""
    from distributed import as_completed

    if window is None:
        threads = sum(client.nthreads().values()) or 1
        window = 4 * threads
    it = iter(tasks)
    meta = {}

    def submit():
        item = next(it, None)
        if item is None:
            return None
        k, task = item
        fut = client.submit(run_task, jobs[task.job], task, pure=False)
        meta[fut.key] = (k, task)
        return fut

    first = [f for f in (submit() for _ in range(window)) if f is not None]
    queue = as_completed(first)
    for fut in queue:
        k, task = meta.pop(fut.key)
        try:
            value = fut.result()
        except Exception as exc:  # this input's failure (or a task that killed every worker it met)
            finish(k, task, error=_reason(exc))
        else:
            finish(k, task, value)
        fut.release()
        nxt = submit()
        if nxt is not None:
            queue.add(nxt)
