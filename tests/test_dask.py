"""Dask (issue 19): blocks of queries on a real LocalCluster on 127.0.0.1 (one per module,
stopped at the end), a worker killed mid-run, and ``hnf batch``."""

from __future__ import annotations

import contextlib
import json
import os
import signal

import numpy as np
import pytest

from hnf_cli.jobs.common import Reporter
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import CENTER, RADIUS, tiny_field

distributed = pytest.importorskip("distributed")

OPTS = ["--k", "32", "--chunk", "64", "--quiet"]


@pytest.fixture(scope="module")
def cluster():
    import logging

    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    client = distributed.Client(cluster)
    try:
        yield cluster, client
    finally:
        client.close()
        cluster.close()


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tf = tiny_field(tmp_path_factory)
    folder = tmp_path_factory.mktemp("dask")
    rng = np.random.default_rng(5)
    d = rng.normal(size=(1024, 3))
    np.save(folder / "pts.npy", CENTER + RADIUS * d / np.linalg.norm(d, axis=1, keepdims=True))
    return tf, folder


def _run(setup, capsys, out, *extra, command="normals"):
    tf, folder = setup
    code, _, err = run_cli([command, tf.checkpoint, "-p", folder / "pts.npy", "-o", folder / out, *OPTS, *extra],
                           capsys)
    assert code == 0, err
    return folder / out, json.loads((folder / out).with_suffix(".report.json").read_text())


def test_scheduler_run_is_byte_identical_to_the_local_run(setup, capsys, cluster):
    local, _ = _run(setup, capsys, "local.h5")
    remote, report = _run(setup, capsys, "remote.h5", "--scheduler", cluster[0].scheduler_address)
    assert remote.read_bytes() == local.read_bytes()
    engine = report["streamed"]
    assert engine["engine"] == "dask" and engine["workers"] == 2 and engine["retried_blocks"] == []
    assert sum(engine["blocks_per_worker"].values()) == 16
    c_local, _ = _run(setup, capsys, "c-local.npy", command="curvature")
    c_remote, _ = _run(setup, capsys, "c-remote.npy", "--scheduler", cluster[0].scheduler_address,
                       command="curvature")
    assert c_remote.read_bytes() == c_local.read_bytes()


class _KillOneWorker(Reporter):
    """A reporter whose progress callback SIGKILLs one worker process after the first block."""

    def __init__(self, client):
        self.client, self.killed = client, None

    def bar(self, description, total, *, extra=None):
        @contextlib.contextmanager
        def bar():
            def update(done, **_):
                if self.killed is None:
                    pids = self.client.run(os.getpid)
                    address = sorted(pids)[0]
                    os.kill(pids[address], signal.SIGKILL)
                    self.killed = address
            yield update
        return bar()


def test_a_killed_worker_has_its_blocks_rerun_and_the_output_is_identical(setup, cluster):
    from hnf_cli.jobs.query import query_normals
    from hnf_cli.point_queries import OperatorOptions

    tf, folder = setup
    opts = OperatorOptions(k=32, chunk=64)
    ref = query_normals(tf.checkpoint, str(folder / "undisturbed.h5"), options=opts, points=str(folder / "pts.npy"))
    reporter = _KillOneWorker(cluster[1])
    got = query_normals(tf.checkpoint, str(folder / "disturbed.h5"), options=opts, points=str(folder / "pts.npy"),
                        scheduler=cluster[0].scheduler_address, reporter=reporter)
    assert reporter.killed is not None
    assert (folder / "disturbed.h5").read_bytes() == (folder / "undisturbed.h5").read_bytes()
    assert got.report["streamed"]["engine"] == "dask" and ref.report["streamed"]["engine"] == "local"
    assert isinstance(got.report["streamed"]["retried_blocks"], list)  # which ones depends on timing
    cluster[1].wait_for_workers(2, timeout=60)  # the nanny restarts the killed worker


def test_batch_runs_jobs_in_dependency_order_and_reports_failures(setup, capsys, cluster):
    tf, folder = setup
    jobs = folder / "jobs.txt"
    pts = folder / "pts.npy"
    jobs.write_text("\n".join([
        "# one good chain (the second reads the points the first wrote), one failing job and its dependent",
        f"hnf normals {tf.checkpoint} -p {pts} -o {folder}/b1.h5 --k 16 --chunk 256 -q",
        f"hnf normals {tf.checkpoint} --points={folder}/b1.h5 -o {folder}/b2.h5 -m fd -q",
        f"hnf normals {folder}/missing.ckpt -p {pts} -o {folder}/x.h5 -q",
        f"hnf merge {folder}/x.h5 -o {folder}/y.h5",
        "",
    ]))
    code, out, err = run_cli(["batch", jobs, "--scheduler", cluster[0].scheduler_address, "--json", "-q"], capsys)
    assert code == 1, err
    assert "internal error" not in err and "Traceback" not in err  # typer.Exit(1) passes through (issue 31)
    report = json.loads(out)
    status = {r["line"]: r["status"] for r in report["results"]}
    assert status == {2: "ok", 3: "ok", 4: "failed", 5: "skipped"}
    failed = next(r for r in report["results"] if r["line"] == 4)
    assert failed["exit_code"] == 1 and "does not exist" in failed["stderr_tail"]
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in report["results"] if r["status"] != "skipped")
    assert (report["ok"], report["failed"], report["skipped"]) == (2, 1, 1)
    assert json.loads((folder / "jobs.report.json").read_text())["jobs"] == 4
    import h5py

    with h5py.File(folder / "b2.h5") as f:
        assert f["normals"].shape == (1024, 3) and f.attrs["method"] == "fd"
    assert not (folder / "y.h5").exists()


def test_batch_refuses_bad_job_files(setup, capsys, tmp_path):
    (tmp_path / "twice.txt").write_text("hnf normals a.ckpt -o o.h5\nhnf normals b.ckpt -o o.h5\n")
    code, _, err = run_cli(["batch", tmp_path / "twice.txt"], capsys)
    assert_one_line_error(code, err, 2, "line 2", "already written")
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    code, _, err = run_cli(["batch", tmp_path / "empty.txt"], capsys)
    assert_one_line_error(code, err, 2, "no hnf command")
    code, _, err = run_cli(["batch", tmp_path / "absent.txt"], capsys)
    assert_one_line_error(code, err, 1, "does not exist")


def test_workers_option_starts_and_stops_a_local_cluster(setup, capsys):
    local, _ = _run(setup, capsys, "w-local.h5", "--chunk", "256")
    out, report = _run(setup, capsys, "w1.h5", "--chunk", "256", "--workers", "1")
    assert out.read_bytes() == local.read_bytes()
    assert report["streamed"]["scheduler"].startswith("tcp://127.0.0.1:")


def test_mesh_marching_cubes_on_dask_gives_the_same_mesh(setup, capsys, cluster):
    import trimesh

    tf, folder = setup
    args = ["mesh", tf.checkpoint, "--resolution", "32", "--k", "16", "--quiet", "--json"]
    code, out, err = run_cli([*args, "-o", folder / "local-mesh.ply"], capsys)
    assert code == 0, err
    code, out, err = run_cli([*args, "-o", folder / "dask-mesh.ply", "--scheduler", cluster[0].scheduler_address],
                             capsys)
    assert code == 0, err
    extraction = json.loads(out)["extraction"]
    assert extraction["engine"] == "dask" and sum(extraction["blocks_per_worker"].values()) >= 1
    assert (folder / "dask-mesh.ply").read_bytes() == (folder / "local-mesh.ply").read_bytes()
    assert len(trimesh.load(folder / "dask-mesh.ply").faces) > 0
