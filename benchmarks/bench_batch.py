"""Benchmark of batch estimation (``poseflex_classic.batch``): speed-up with Dask workers, client memory.

``speed``: ``--inputs`` datasets of ``--frames`` G3 frames each (different seeds), one method,
wall time of one process against a local Dask cluster of ``--workers`` processes (the cluster's
start-up is timed apart; the per-scene set-up -- the estimator's compile and tables, once per
worker -- is measured by one task of one frame on a fresh cluster). The outputs are compared byte
for byte.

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


def speed(args) -> None:
    root = Path(args.data or tempfile.mkdtemp(prefix="pf-batch-"))
    inputs = make_inputs(root, args.inputs, args.frames)
    jobs = [Job("flex", str(d), args.method) for d in inputs]
    frames = args.inputs * args.frames
    # one process; its own set-up (first estimator) is inside, as a user sees it
    t0 = time.perf_counter()
    run_batch(jobs, root / "serial")
    serial = time.perf_counter() - t0
    # the set-up alone: one frame on a fresh process
    c, client, start = cluster(args.workers)
    one = root / "one_frame"  # the first input's first frame alone
    if not one.exists():
        (one / "masks").mkdir(parents=True)
        for f in ("scene.yaml", "camera.yaml"):
            shutil.copy(inputs[0] / f, one)
        mask = sorted((inputs[0] / "masks").glob("*.png"))[0]
        shutil.copy(mask, one / "masks" / mask.name)
    t0 = time.perf_counter()
    run_batch([Job("flex", str(one), args.method)], root / "one", client=client)
    first = time.perf_counter() - t0
    client.close()
    c.close()
    c, client, start = cluster(args.workers)
    t0 = time.perf_counter()
    run_batch(jobs, root / "dask", client=client)
    parallel = time.perf_counter() - t0
    client.close()
    c.close()
    same = all((root / "serial" / f"{d.name}.csv").read_bytes() == (root / "dask" / f"{d.name}.csv").read_bytes() for d in inputs)
    print(f"method {args.method}, {args.inputs} inputs x {args.frames} frames = {frames} frames, {os.cpu_count()} cores")
    print(f"one process:          {serial:7.1f} s wall ({1000 * serial / frames:.0f} ms/frame)")
    print(f"{args.workers} Dask workers:       {parallel:7.1f} s wall ({1000 * parallel / frames:.0f} ms/frame), cluster start {start:.1f} s apart")
    print(f"speed-up:             {serial / parallel:7.2f} x")
    print(f"per-scene set-up:     {first:7.1f} s (one frame on a fresh worker: compiles and tables), "
          f"{100 * first / parallel:.0f} % of the Dask run")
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
