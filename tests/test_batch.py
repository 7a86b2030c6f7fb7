"""Many inputs at once (``poseflex_classic.batch``): the same values as one-by-one runs, here and
on a real Dask cluster of processes, through a lost worker and among bad inputs."""

from __future__ import annotations

import os
import signal

import cv2
import numpy as np
import pytest

from poseflex_classic.batch import QUIET_DASK, Job, local_cluster, plan_job, run_batch
from poseflex_classic.cli import main
from poseflex_classic.flex.eval.pipeline import estimate_dataset

distributed = pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two small datasets and a video of the first one's colour images."""
    root = tmp_path_factory.mktemp("batch")
    for k, n in ((1, 7), (2, 5)):
        assert main(["simulate", "flex", "--out", str(root / f"ds{k}"), "--n", str(n), "--seed", str(k), "--no-progress"]) == 0
    frames = sorted((root / "ds1" / "images").glob("*.png"))
    first = cv2.imread(str(frames[0]))
    video = root / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (first.shape[1], first.shape[0]))
    for p in frames:
        writer.write(cv2.imread(str(p)))
    writer.release()
    return root


@pytest.fixture(scope="module")
def client():
    import dask

    # a loaded 2-core machine can take long to start two worker processes
    with dask.config.set({"distributed.comm.timeouts.connect": "90s"}):
        try:
            cluster = local_cluster(2)
        except RuntimeError:  # one more try: a start that timed out is not what these tests check
            cluster = local_cluster(2)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def _jobs(root, method="skeleton"):
    scene = str(root / "ds1" / "scene.yaml")
    return [
        Job("flex", str(root / "ds1"), method),
        Job("flex", str(root / "ds2"), method),
        Job("flex", str(root / "clip.avi"), method, scene=scene),
    ]


def _one_by_one(root, method="skeleton"):
    scene = root / "ds1" / "scene.yaml"
    return {
        "ds1": estimate_dataset(root / "ds1", method),
        "ds2": estimate_dataset(root / "ds2", method),
        "clip": estimate_dataset(root / "clip.avi", method, scene=scene),
    }


@pytest.fixture(scope="module")
def expected(inputs):
    return _one_by_one(inputs)


def test_chunks_cover_every_frame_and_a_temporal_method_gets_whole_inputs(inputs):
    tasks = plan_job(0, Job("flex", str(inputs / "ds1"), "skeleton"), chunk=3)
    assert [(t.start, t.stop) for t in tasks] == [(0, 2), (2, 5), (5, 7)]  # even, at most 3 each
    assert sum(t.n_frames for t in tasks) == 7
    for chunk in range(1, 9):
        sizes = [t.n_frames for t in plan_job(0, Job("flex", str(inputs / "ds1"), "skeleton"), chunk=chunk)]
        assert sum(sizes) == 7 and max(sizes) <= chunk and max(sizes) - min(sizes) <= 1
        assert len(sizes) == -(-7 // chunk)
    (whole,) = plan_job(0, Job("flex", str(inputs / "ds1"), "track"), chunk=3)
    assert (whole.start, whole.stop, whole.n_frames) == (0, None, 7)


def test_a_video_gets_few_tasks(inputs, monkeypatch):
    from poseflex_classic import batch

    video = _jobs(inputs)[2]
    assert len(plan_job(0, video, chunk=1)) == 7
    monkeypatch.setattr(batch, "VIDEO_TASKS", 3)  # each task decodes the frames before its range
    tasks = plan_job(0, video, chunk=1)
    assert [(t.start, t.stop) for t in tasks] == [(0, 2), (2, 5), (5, 7)]
    assert len(plan_job(0, _jobs(inputs)[0], chunk=1)) == 7  # a folder's frames are read alone


def test_serial_batch_equals_one_by_one(inputs, expected, tmp_path):
    report = run_batch(_jobs(inputs), tmp_path, chunk=2)
    assert not report.failed and report.frames == 7 + 5 + 7
    for name, text in expected.items():
        assert (tmp_path / f"{name}.csv").read_text() == text
        assert (tmp_path / f"{name}.csv.meta.json").exists()


@pytest.mark.slow
def test_cluster_batch_equals_one_by_one(inputs, expected, client, tmp_path):
    import dask

    # the local cluster's workers run with its quiet settings (no profiler, slow ticks)
    settings = client.run(lambda: {k: dask.config.get(k) for k in QUIET_DASK})
    assert len(settings) == 2 and all(s == QUIET_DASK for s in settings.values())
    assert client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.WORKER_SATURATION) == 1.0
    nannies = client.cluster.workers.values()  # in this process: their memory monitors every second
    assert [n.periodic_callbacks["memory_monitor"].callback_time for n in nannies] == [1000, 1000]
    report = run_batch(_jobs(inputs), tmp_path, client=client, chunk=2, window=3)
    assert not report.failed
    for name, text in expected.items():
        assert (tmp_path / f"{name}.csv").read_text() == text


@pytest.mark.slow
def test_a_worker_killed_mid_run_loses_no_frame_and_changes_no_value(inputs, expected, client, tmp_path):
    pids = client.run(os.getpid)
    killed = []

    def kill_one(done):
        if done == 1 and not killed:
            pid = next(iter(pids.values()))
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    report = run_batch(_jobs(inputs), tmp_path, client=client, chunk=1, window=4, on_result=kill_one)
    assert killed and not report.failed
    assert killed[0] not in client.run(os.getpid).values()  # that process is gone
    import dask

    settings = client.run(lambda: {k: dask.config.get(k) for k in QUIET_DASK})  # a restarted worker's too
    assert all(s == QUIET_DASK for s in settings.values())
    for name, text in expected.items():
        assert (tmp_path / f"{name}.csv").read_text() == text


@pytest.mark.slow
def test_with_a_cluster_the_workers_say_which_methods_are_temporal(inputs, client, tmp_path, monkeypatch):
    from poseflex_classic import estimators

    here = run_batch([Job("flex", str(inputs / "ds2"), "track")], tmp_path / "here", chunk=2)
    assert not here.failed

    def imported(name):
        raise AssertionError(f"the client imported {name}'s code")

    monkeypatch.setattr(estimators, "get_flex", imported)  # the client's only; the workers have their own
    done = []
    jobs = [Job("flex", str(inputs / "ds2"), "track"), Job("flex", str(inputs / "ds1"), "skeleton")]
    report = run_batch(jobs, tmp_path / "there", client=client, chunk=2, on_result=done.append)
    assert not report.failed
    assert done[-1] == 1 + 4  # track: the whole input in one task; skeleton: 7 frames in 4
    assert (tmp_path / "there" / "ds2.csv").read_text() == (tmp_path / "here" / "ds2.csv").read_text()


def test_bad_inputs_are_their_own_failed_outputs(inputs, expected, tmp_path):
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "scene.yaml").write_text("camera: [not, a, file]\n")
    jobs = [Job("flex", str(tmp_path / "missing"), "skeleton"), Job("flex", str(bad), "skeleton"), *_jobs(inputs)[:2]]
    out = tmp_path / "out"
    report = run_batch(jobs, out, chunk=3)
    assert set(report.failed) == {str(tmp_path / "missing"), str(bad)}
    assert "not a dataset folder" in report.failed[str(tmp_path / "missing")]
    assert (out / "broken.csv").read_text() == "" and "error" in (out / "broken.csv.meta.json").read_text()
    assert (out / "ds1.csv").read_text() == expected["ds1"]
    assert (out / "ds2.csv").read_text() == expected["ds2"]


def test_cli_exit_status_says_how_many_inputs_failed(inputs, tmp_path, capsys):
    code = main(["estimate", "flex", str(inputs / "ds2"), str(tmp_path / "nope"), "--out-dir", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "1 of 2 inputs failed" in err
    assert np.count_nonzero(np.array([len(line) for line in (tmp_path / "ds2.csv").read_text().splitlines()])) == 6
    code = main(["estimate", "flex", str(inputs / "ds1"), str(inputs / "ds2"), "--no-progress"])
    assert code == 2 and "--out-dir" in capsys.readouterr().err


def test_cli_workers_start_the_quiet_local_cluster(inputs, expected, tmp_path, monkeypatch):
    from poseflex_classic import batch

    started = []

    def spy(n):
        started.append(n)
        return local_cluster(n)

    monkeypatch.setattr(batch, "local_cluster", spy)
    out = tmp_path / "w"
    args = ["estimate", "flex", str(inputs / "ds2"), "--out-dir", str(out), "--workers", "1", "--no-progress"]
    assert main(args) == 0
    assert started == [1]
    assert (out / "ds2.csv").read_text() == expected["ds2"]


def test_same_output_name_twice_is_bad_usage(inputs, tmp_path):
    with pytest.raises(ValueError, match="share an output name"):
        run_batch([Job("flex", str(inputs / "ds1"), "skeleton")] * 2, tmp_path)


def test_markers_inputs_in_a_batch(tmp_path, capsys):
    ds = tmp_path / "m"
    assert main(["simulate", "markers", "--out", str(ds), "--n", "3", "--experiment", "j1", "--no-progress"]) == 0
    one = tmp_path / "one.csv"
    assert main(["estimate", "markers", str(ds), "--out", str(one), "--no-progress"]) == 0
    assert main(["estimate", "markers", str(ds), "--out-dir", str(tmp_path / "many"), "--no-progress"]) == 0
    capsys.readouterr()
    assert (tmp_path / "many" / "m.csv").read_text() == one.read_text()


class _Thing:
    """A picklable stand-in for a scene."""

    def __init__(self, k):
        self.k = k


def test_estimator_cache_is_bounded_and_keyed_by_content(monkeypatch):
    import gc
    import weakref

    from poseflex_classic import batch, estimators

    built = []
    monkeypatch.setattr(estimators, "make_flex", lambda method, scene, **o: built.append(scene.k) or ("est", scene.k))
    batch._estimator.cache_clear()
    try:
        things = [_Thing(k) for k in range(batch.ESTIMATORS_KEPT + 2)]
        refs = [weakref.ref(t) for t in things]
        job = Job("flex", "unused", "fit")
        assert [batch._build(job, t) for t in things] == [("est", k) for k in range(len(things))]
        assert batch._build(job, _Thing(len(things) - 1)) == ("est", len(things) - 1)  # a copy: no new build
        assert built == list(range(len(things)))
        del things
        gc.collect()
        alive = [r() is not None for r in refs]
        assert alive == [False] * 2 + [True] * batch.ESTIMATORS_KEPT  # the oldest scenes are let go
        batch._build(job, _Thing(0))  # dropped: built again
        assert built[-1] == 0 and len(built) == len(refs) + 1
        assert batch._estimator.cache_info().currsize == batch.ESTIMATORS_KEPT
    finally:
        batch._estimator.cache_clear()


def test_an_estimator_is_built_with_the_cycle_collector_paused(monkeypatch):
    import gc
    import weakref

    from poseflex_classic import batch, estimators

    seen = []

    class Cycle:
        pass

    def build(method, scene, **options):
        seen.append(gc.isenabled())
        a, b = Cycle(), Cycle()
        a.b, b.a = b, a  # garbage only the collector can free
        return weakref.ref(a)

    monkeypatch.setattr(estimators, "make_flex", build)
    batch._estimator.cache_clear()
    try:
        assert gc.isenabled()
        ref = batch._build(Job("flex", "unused", "fit"), _Thing(0))
        assert seen == [False] and gc.isenabled()  # paused over the build, on again after it
        assert not gc.get_freeze_count()  # the set-up's survivors are not frozen ...
        gc.collect()
        assert ref() is None  # ... and still collectable
        gc.disable()
        try:
            batch._build(Job("flex", "unused", "fit"), _Thing(1))
            assert seen == [False, False] and not gc.isenabled()  # off stays off
        finally:
            gc.enable()
    finally:
        batch._estimator.cache_clear()


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="glibc/Linux page-fault counts")
def test_untrim_malloc_stops_a_page_fault_per_array():
    """Under Dask's MALLOC_TRIM_THRESHOLD_ every 1 MiB array faults its pages in afresh; not after."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        """
        import resource, numpy as np
        from poseflex_classic import batch
        def faults():
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(200):
                np.ones(2**17).sum()  # 1 MiB, written then freed
            return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
        before = faults()
        done = batch._untrim_malloc()
        print(before, faults(), done, batch._untrim_malloc())
        """
    )
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"}
    before, after, done, second = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    if done != "True":
        pytest.skip("not glibc")
    assert int(before) > 200 * 200 and int(after) < int(before) // 20 and second == "False"
