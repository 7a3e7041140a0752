"""The jobs behind the commands, called from Python (hnf_cli.jobs): report objects and idiomatic errors."""

from __future__ import annotations

import pytest

from hnf_cli import jobs
from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.point_queries import OperatorOptions

FAST = dict(steps=2, pool_size=256, batch=64, log2_table_size=10)


def test_train_then_query_from_python(tmp_path):
    trained = jobs.train_field(shape="sphere", output=tmp_path / "s.ckpt", **FAST)
    assert isinstance(trained, jobs.TrainReport)
    assert trained.output.is_file() and trained.report["sha256"] == trained.sha256
    assert trained.report["source"] == "sphere"
    # points from a file, so that the barely trained field needs no zero level set
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n0.5,0,0\n0,0.5,0\n")
    result = jobs.query_normals(trained.output, str(tmp_path / "n.npy"), points=str(points),
                                options=OperatorOptions(method="fd"))
    assert isinstance(result, jobs.QueryReport)
    assert result.values["normals"].shape == (2, 3) and result.points.shape == (2, 3)
    assert result.report_path.is_file() and result.report["points"] == 2


def test_job_errors_are_value_and_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        jobs.query_normals(tmp_path / "missing.ckpt")
    with pytest.raises(ValueError, match="--seed"):
        jobs.train_field(shape="sphere", output=tmp_path / "s.ckpt", seed=-1, **FAST)
    with pytest.raises(ValueError, match="choose one of"):
        jobs.sweep_sigma(tmp_path / "missing.ckpt", tmp_path / "m.obj", method="ad")
    assert issubclass(HnfUsageError, HnfError) and issubclass(HnfFileNotFoundError, HnfError)
    assert HnfFileNotFoundError.exit_code == 1 and HnfUsageError.exit_code == 2
