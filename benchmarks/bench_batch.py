"""Benchmark of batch estimation (``poseflex_classic.batch``): speed-up with Dask workers, client memory.

``speed``: ``--inputs`` datasets of ``--frames`` G3 frames each (different seeds), one method,
wall time of one process against a local Dask cluster of ``--workers`` processes, ``--pairs``
times in turn (who goes first alternates; the machine may be shared, so each pair's ratio and the
median count, with the load average). Each one-process run builds its estimator afresh (from the
disk cache, as a new process would); each Dask run gets a fresh cluster, whose start is timed
apart. The CPU time of the process, or of all workers, is printed beside the wall time. The
per-worker set-up -- imports and the estimator, once per worker -- is timed on a fresh cluster.
The outputs are compared byte for byte.

``memory``: one dataset whose ``--frames`` frames all link to one mask file (``--empty``: an
all-background mask, so each frame is only read and answered ``empty-mask``, to reach many
frames fast), run with the cluster after a small warm-up run (imports); the client's peak traced
Python memory (tracemalloc) and its resident set size, for each size given.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_batch.py speed --inputs 8 --frames 40 --method fit
    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_batch.py memory --frames 1000 20000 --method skeleton
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

from poseflex_classic.batch import Job, run_batch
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
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    c = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(c)
    client.wait_for_workers(n)
    return c, client, time.perf_counter() - t0


def _cpu_seconds() -> float:
    """This process's user and system CPU time."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _setup_probe(job) -> float:
    """On a fresh worker: seconds to import the estimator's code and build it (the set-up)."""
    t0 = time.perf_counter()
    from poseflex_classic import batch

    _, scene = batch._flex_source(job)
    batch._build(job, scene)
    return time.perf_counter() - t0


def _serial(jobs, out):
    """One process, as ``estimate flex ... --out-dir`` without workers; its set-up inside."""
    from poseflex_classic import batch

    batch._estimator.cache_clear()  # each run builds its estimator (from the disk cache), as a new process would
    c0, t0 = _cpu_seconds(), time.perf_counter()
    run_batch(jobs, out)
    return time.perf_counter() - t0, _cpu_seconds() - c0


def _dask(jobs, out, workers):
    """A fresh local cluster (its start timed apart); wall time of the batch, the workers' CPU."""
    c, client, start = cluster(workers)
    try:
        c0 = sum(client.run(_cpu_seconds).values())
        t0 = time.perf_counter()
        run_batch(jobs, out, client=client)
        wall = time.perf_counter() - t0
        cpu = sum(client.run(_cpu_seconds).values()) - c0
    finally:
        client.close()
        c.close()
    return wall, cpu, start


def speed(args) -> None:
    root = Path(args.data or tempfile.mkdtemp(prefix="pf-batch-"))
    inputs = make_inputs(root, args.inputs, args.frames)
    jobs = [Job("flex", str(d), args.method) for d in inputs]
    frames = args.inputs * args.frames
    run_batch(jobs[:1], root / "warm")  # imports, the disk cache of the scene's set-up
    print(f"method {args.method}, {args.inputs} inputs x {args.frames} frames = {frames} frames, {os.cpu_count()} cores; "
          f"{args.pairs} pairs, one process and {args.workers} Dask workers in turn")
    print(" pair   load  one process (CPU)    Dask workers (CPU)   cluster start  speed-up")
    ratios, d_walls, same = [], [], True
    for k in range(args.pairs):
        load = os.getloadavg()[0]
        order = ("serial", "dask") if k % 2 == 0 else ("dask", "serial")  # alternate who goes first
        got = {}
        for what in order:
            if what == "serial":
                got[what] = _serial(jobs, root / "serial")
            else:
                got[what] = _dask(jobs, root / "dask", args.workers)
        (s_wall, s_cpu), (d_wall, d_cpu, start) = got["serial"], got["dask"]
        ratios.append(s_wall / d_wall)
        d_walls.append(d_wall)
        same &= all(
            (root / "serial" / f"{d.name}.csv").read_bytes() == (root / "dask" / f"{d.name}.csv").read_bytes() for d in inputs
        )
        print(f" {k + 1:4d} {load:6.1f}  {s_wall:6.1f} s ({s_cpu:5.1f} s)  {d_wall:6.1f} s ({d_cpu:5.1f} s)"
              f"  {start:10.1f} s  {s_wall / d_wall:7.2f} x")
    print(f"median speed-up:      {statistics.median(ratios):.2f} x (min {min(ratios):.2f}, max {max(ratios):.2f}); "
          f"load average now {os.getloadavg()[0]:.1f}")
    # the per-scene set-up on a fresh worker: imports and the estimator (from the disk cache)
    c, client, _ = cluster(args.workers)
    try:
        setup = client.run(_setup_probe, jobs[0])
    finally:
        client.close()
        c.close()
    mean = statistics.mean(setup.values())
    share = 100 * mean / statistics.median(d_walls)
    print(f"per-worker set-up:    {mean:.1f} s (imports and the estimator, each fresh worker at once), "
          f"{share:.0f} % of the median Dask run")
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
