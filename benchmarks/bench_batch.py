"""Benchmark of batch estimation (``poseflex_classic.batch``): speed-up with Dask workers, client memory.

``speed``: ``--inputs`` datasets of ``--frames`` G3 frames each (different seeds), one method,
wall time of one process against a local Dask cluster of ``--workers`` processes, ``--pairs``
times in turn (who goes first alternates; each pair's ratio and the median count). The one
process is a fresh interpreter, as a user starts it (imports and the estimator's set-up inside,
the interpreter's start outside); each Dask run gets a fresh cluster, whose start is timed apart.

The machine may be shared. Under the kernel's autogroup scheduling each session gets an equal
share of the cores, so while other sessions are busy two processes of this one get no more CPU
than one: before each pair, the cores that 1 and 2 spinning processes get are printed
(:func:`cores_here`), and beside each wall time the CPU time (user+sys) of every process. The
CPU-bound estimate is the speed-up if each worker had a core of its own: the one process's CPU
time over the busiest worker's plus its share of the client's (client, scheduler and nannies).
The per-worker set-up (imports, the estimator, the first frame's compiled kernels) is timed on
a fresh cluster. The outputs are compared byte for byte.

``memory``: one dataset whose ``--frames`` frames all link to one mask file (``--empty``: an
all-background mask, so each frame is only read and answered ``empty-mask``, to reach many
frames fast), run with the cluster after a small warm-up run (imports); the client's peak traced
Python memory (tracemalloc) and its resident set size, for each size given.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_batch.py speed --inputs 8 --frames 40 --method fit
    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_batch.py memory --frames 1000 20000 --method skeleton
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

from poseflex_classic.batch import Job, local_cluster, run_batch
from poseflex_classic.cli import main


def make_inputs(root: Path, k: int, n: int) -> list[Path]:
    out = []
    for i in range(k):
        d = root / f"ds{i:02d}"
        if not d.exists():
            main(["simulate", "flex", "--out", str(d), "--n", str(n), "--seed", str(100 + i), "--no-progress"])
        out.append(d)
    return out


def cluster(n):
    from distributed import Client

    t0 = time.perf_counter()
    c = local_cluster(n)  # as ``--workers N`` starts it
    client = Client(c)
    client.wait_for_workers(n)
    return c, client, time.perf_counter() - t0


def _cpu_seconds() -> float:
    """This process's user and system CPU time (all its threads)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        sum(range(1000))


def cores_here(n: int, seconds: float = 2.0) -> float:
    """CPU cores that ``n`` spinning processes of this session get now (CPU seconds / wall).

    On a shared machine with the kernel's autogroup scheduling each session gets an equal share
    of the cores: while other sessions are busy, two processes of this one get no more CPU than
    one, and no parallel speed-up can show in wall time.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    ps = [ctx.Process(target=_spin, args=(seconds,)) for _ in range(n)]
    for p in ps:
        p.start()
    for p in ps:
        p.join()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime) / wall


def _setup_probe(job) -> tuple[float, float]:
    """On a fresh worker: wall and CPU seconds to import the estimator's code, build it and
    estimate its first frame (numba loads its cached kernels then), less a second frame's time."""
    from poseflex_classic import batch
    from poseflex_classic.batch import Task

    c0, t0 = _cpu_seconds(), time.perf_counter()
    batch.run_task(job, Task(0, 0, 1, 1))
    c1, t1 = _cpu_seconds(), time.perf_counter()
    batch.run_task(job, Task(0, 1, 2, 1))
    c2, t2 = _cpu_seconds(), time.perf_counter()
    return (t1 - t0) - (t2 - t1), (c1 - c0) - (c2 - c1)


def _serial_child(paths: list[str], method: str, out: str) -> None:
    """In a fresh process: the batch without workers, its wall and CPU seconds on stdout."""
    jobs = [Job("flex", p, method) for p in paths]
    c0, t0 = _cpu_seconds(), time.perf_counter()
    run_batch(jobs, out)
    print(json.dumps({"wall": time.perf_counter() - t0, "cpu": _cpu_seconds() - c0}))


def _serial(jobs, out):
    """One process as a user starts it (a fresh interpreter: imports and set-up inside; the
    interpreter's start outside, as the cluster's start is outside the Dask run)."""
    import subprocess
    import sys

    cmd = [sys.executable, __file__, "_serial", "--method", jobs[0].method, "--out", str(out), *(j.path for j in jobs)]
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    got = json.loads(r.stdout.strip().splitlines()[-1])
    return got["wall"], got["cpu"]


def _dask(jobs, out, workers):
    """A fresh local cluster (its start timed apart): wall time of the batch, the CPU time of
    each worker process, and of this process (client, scheduler and nannies)."""
    from distributed import get_task_stream

    c, client, start = cluster(workers)
    try:
        c0, h0 = client.run(_cpu_seconds), _cpu_seconds()
        t0 = time.perf_counter()
        with get_task_stream(client) as stream:
            run_batch(jobs, out, client=client)
        wall = time.perf_counter() - t0
        here = _cpu_seconds() - h0
        c1 = client.run(_cpu_seconds)
    finally:
        client.close()
        c.close()
    return wall, [c1[w] - c0[w] for w in c1 if w in c0], here, start, _tail(stream.data)


def _tail(stream) -> float:
    """Seconds between the first worker's last task ending and the last worker's (one idles)."""
    ends: dict[str, float] = {}
    for t in stream:
        stop = max(s["stop"] for s in t["startstops"] if s["action"] == "compute")
        ends[t["worker"]] = max(ends.get(t["worker"], stop), stop)
    return max(ends.values()) - min(ends.values()) if len(ends) > 1 else 0.0


def speed(args) -> None:
    root = Path(args.data or tempfile.mkdtemp(prefix="pf-batch-"))
    inputs = make_inputs(root, args.inputs, args.frames)
    jobs = [Job("flex", str(d), args.method) for d in inputs]
    frames = args.inputs * args.frames
    _serial(jobs[:1], root / "warm")  # the disk caches of the scene's set-up (compiled model, kernels)
    print(f"method {args.method}, {args.inputs} inputs x {args.frames} frames = {frames} frames, {os.cpu_count()} cores; "
          f"{args.pairs} pairs, one process and {args.workers} Dask workers in turn")
    print("(cores: what 1 and 2 spinning processes of this session get just before the pair; "
          "CPU: user+sys; Dask CPU: the busiest worker / all workers / client+scheduler+nannies; "
          "tail: one worker idle at the end)")
    print(" pair  load  cores 1/2   one process wall (CPU)   Dask wall (CPU busiest / all / client)   tail  speed-up  CPU-bound")
    rows, same = [], True
    for k in range(args.pairs):
        load = os.getloadavg()[0]
        spin = (cores_here(1), cores_here(2))
        order = ("serial", "dask") if k % 2 == 0 else ("dask", "serial")  # alternate who goes first
        got = {}
        for what in order:
            if what == "serial":
                got[what] = _serial(jobs, root / "serial")
            else:
                got[what] = _dask(jobs, root / "dask", args.workers)
        (s_wall, s_cpu), (d_wall, d_cpus, d_here, start, tail) = got["serial"], got["dask"]
        # wall time if each worker had a core of its own: the busiest worker's CPU time, plus its
        # share of the client's (on a machine of as many cores as workers)
        bound = s_cpu / (max(d_cpus) + d_here / args.workers)
        rows.append((s_wall / d_wall, bound, s_cpu, sum(d_cpus) + d_here, d_wall, start))
        same &= all(
            (root / "serial" / f"{d.name}.csv").read_bytes() == (root / "dask" / f"{d.name}.csv").read_bytes() for d in inputs
        )
        print(f" {k + 1:4d} {load:5.1f}  {spin[0]:4.2f}/{spin[1]:4.2f}  {s_wall:10.1f} s ({s_cpu:5.1f} s)"
              f"  {d_wall:10.1f} s ({max(d_cpus):5.1f} / {sum(d_cpus):5.1f} / {d_here:4.1f} s)  {tail:4.1f} s"
              f"  {s_wall / d_wall:7.2f} x  {bound:7.2f} x", flush=True)
    med = [statistics.median(r[i] for r in rows) for i in range(6)]
    print(f"median speed-up:      {med[0]:.2f} x wall (min {min(r[0] for r in rows):.2f}, max {max(r[0] for r in rows):.2f}); "
          f"{med[1]:.2f} x CPU-bound estimate; load average now {os.getloadavg()[0]:.1f}")
    print(f"CPU per frame:        one process {1000 * med[2] / frames:.0f} ms, Dask (all processes) {1000 * med[3] / frames:.0f} ms "
          f"(x {med[3] / med[2]:.2f}); cluster start {med[5]:.1f} s apart")
    # the per-worker set-up on a fresh cluster: imports, the estimator, the first frame's kernels
    c, client, _ = cluster(args.workers)
    try:
        setup = list(client.run(_setup_probe, jobs[0]).values())
    finally:
        client.close()
        c.close()
    wall = statistics.mean(w for w, _ in setup)
    cpu = statistics.mean(c for _, c in setup)
    print(f"per-worker set-up:    {wall:.1f} s wall, {cpu:.1f} s CPU (imports, estimator, first frame's kernels; each fresh "
          f"worker at once), {100 * wall / med[4]:.0f} % of the median Dask run")
    print(f"outputs identical:    {same}")
    if not args.data:
        shutil.rmtree(root)


def memory(args) -> None:
    root = Path(tempfile.mkdtemp(prefix="pf-batchmem-"))
    (src,) = make_inputs(root, 1, 1)
    mask = next((src / "masks").glob("*.png"))
    if args.empty:
        import cv2
        import numpy as np

        m = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
        mask = root / "empty.png"
        cv2.imwrite(str(mask), np.zeros_like(m))
    c, client, _ = cluster(args.workers)
    print(f"method {args.method}, {args.workers} workers, chunk {args.chunk}, {'empty' if args.empty else 'arm'} masks; client memory")
    for n in [50, *args.frames]:  # the first, small run only warms up (imports, first calls)
        d = root / f"big{n}"
        (d / "masks").mkdir(parents=True)
        shutil.copy(src / "scene.yaml", d)
        shutil.copy(src / "camera.yaml", d)
        for i in range(n):
            (d / "masks" / f"{i:06d}.png").symlink_to(mask)
        tracemalloc.start()
        t0 = time.perf_counter()
        report = run_batch([Job("flex", str(d), args.method)], root / f"out{n}", client=client, chunk=args.chunk)
        wall = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if n == 50:
            continue
        print(f"{n:6d} frames: {wall:7.1f} s, peak traced {peak / 2**20:6.2f} MiB, max RSS so far {rss:6.0f} MiB, failed {len(report.failed)}")
    client.close()
    c.close()
    shutil.rmtree(root)


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--inputs", type=int, default=8)
    s.add_argument("--frames", type=int, default=40)
    s.add_argument("--method", default="fit")
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--data", default=None, help="keep the datasets in this folder")
    s.add_argument("--pairs", type=int, default=3, help="one-process and Dask runs, in turn")
    s.set_defaults(func=speed)
    c = sub.add_parser("_serial", help="(internal) the one-process run of speed, in a fresh process")
    c.add_argument("paths", nargs="+")
    c.add_argument("--method", default="fit")
    c.add_argument("--out", required=True)
    c.set_defaults(func=lambda a: _serial_child(a.paths, a.method, a.out))
    m = sub.add_parser("memory")
    m.add_argument("--frames", type=int, nargs="+", default=[1000, 20000])
    m.add_argument("--method", default="skeleton")
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--chunk", type=int, default=100)
    m.add_argument("--empty", action="store_true", help="all-background masks (fast frames)")
    m.set_defaults(func=memory)
    args = ap.parse_args()
    args.func(args)


if __name__ == "__main__":
    run()
