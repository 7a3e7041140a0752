"""Tests of hnf_cli.evaluation.metrics on hand-computed inputs."""

from __future__ import annotations

import numpy as np
import pytest

from hnf_cli.errors import HnfError
from hnf_cli.evaluation.metrics import (
    angle_errors_deg,
    angular_accuracy,
    curvature_metrics,
    curvature_rre,
    curvature_rre_mean,
    invalid_normals,
    mean_angle_deg,
    normal_l2,
    normal_metrics,
)


@pytest.fixture()
def normals():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(100, 3))
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_identical(normals):
    m = normal_metrics(normals, normals)
    assert m["ang_deg"] < 1e-6 and m["l2"] < 1e-12
    assert m["aa1"] == 100.0 and m["aa2"] == 100.0
    assert m["n"] == 100 and m["n_invalid"] == 0


def test_prediction_length_does_not_matter(normals):
    scale = np.linspace(0.1, 50, 100)[:, None]
    assert mean_angle_deg(normals * scale, normals) < 1e-6
    assert normal_l2(normals * scale, normals) < 1e-12
    assert mean_angle_deg(normals * 1e300, normals) < 1e-6


def test_flipped_is_180(normals):
    pred = normals.copy()
    pred[:10] *= -1
    ang = angle_errors_deg(pred, normals)
    np.testing.assert_allclose(ang[:10], 180.0)
    assert np.all(ang[10:] < 1e-6)
    assert normal_l2(pred, normals) == pytest.approx(10 * 2.0 / 100)
    assert angular_accuracy(pred, normals, 1.0) == pytest.approx(90.0)


def test_known_angles():
    gt = np.tile([0.0, 0.0, 1.0], (4, 1))
    deg = np.array([0.5, 1.5, 45.0, 90.0])
    t = np.radians(deg)
    pred = np.stack([np.sin(t), np.zeros(4), np.cos(t)], 1)
    np.testing.assert_allclose(angle_errors_deg(pred, gt), deg, atol=1e-10)
    assert mean_angle_deg(pred, gt) == pytest.approx(deg.mean())
    m = normal_metrics(pred, gt)
    assert m["aa1"] == 25.0 and m["aa2"] == 50.0
    l2 = 2 * np.sin(t / 2)  # chord length of unit vectors at angle t
    assert m["l2"] == pytest.approx(l2.mean())
    assert m["median_ang_deg"] == pytest.approx(23.25)


def test_small_angles_are_accurate():
    t = 1e-9
    pred = np.array([[np.sin(t), 0.0, np.cos(t)]])
    gt = np.array([[0.0, 0.0, 1.0]])
    assert angle_errors_deg(pred, gt)[0] == pytest.approx(np.degrees(t), rel=1e-6)


def test_invalid_normals_count_as_flipped(normals):
    pred = normals.copy()
    pred[0] = np.nan
    pred[1, 2] = np.inf
    pred[2] = 0.0
    assert invalid_normals(pred).tolist()[:4] == [True, True, True, False]
    ang = angle_errors_deg(pred, normals)
    np.testing.assert_array_equal(ang[:3], 180.0)
    m = normal_metrics(pred, normals)
    assert m["n_invalid"] == 3
    assert m["ang_deg"] == pytest.approx(3 * 180.0 / 100)
    assert m["l2"] == pytest.approx(3 * 2.0 / 100)
    assert m["aa1"] == pytest.approx(97.0)


def test_normal_shape_errors(normals):
    with pytest.raises(HnfError, match="shapes"):
        normal_metrics(normals[:5], normals)
    with pytest.raises(HnfError, match="shapes"):
        normal_l2(normals[:, 0], normals[:, 0])
    bad = normals.copy()
    bad[0] = 0
    with pytest.raises(HnfError, match="ground-truth normals"):
        mean_angle_deg(normals, bad)


def test_rre_hand_computed():
    gt = np.array([2.0, -4.0, 0.5, 0.0])
    pred = np.array([3.0, -2.0, 1.0, -0.25])
    # |d| / max(|k|, 1): 1/2, 2/4, 0.5/1, 0.25/1
    expected = np.array([0.5, 0.5, 0.5, 0.25])
    np.testing.assert_allclose(curvature_rre(pred, gt), expected)
    assert curvature_rre_mean(pred, gt) == pytest.approx(expected.mean())
    m = curvature_metrics(pred, gt)
    assert m["rre_mean"] == pytest.approx(0.4375)
    assert m["rre_rms"] == pytest.approx(np.sqrt(np.mean(expected**2)))
    assert m["rre_median"] == pytest.approx(0.5)
    assert m["rre_mean_finite"] == pytest.approx(0.4375)
    assert m["n"] == 4 and m["n_invalid"] == 0


def test_rre_sign_matters():
    assert curvature_rre(np.array([-2.0]), np.array([2.0]))[0] == pytest.approx(2.0)


def test_rre_nonfinite():
    gt = np.array([1.0, 2.0, 3.0])
    pred = np.array([1.5, np.nan, -np.inf])
    err = curvature_rre(pred, gt)
    assert err[0] == pytest.approx(0.5) and np.isinf(err[1:]).all()
    m = curvature_metrics(pred, gt)
    assert m["n_invalid"] == 2
    assert np.isinf(m["rre_mean"]) and np.isinf(m["rre_rms"])
    assert m["rre_mean_finite"] == pytest.approx(0.5)
    assert np.isnan(curvature_metrics(np.full(3, np.nan), gt)["rre_mean_finite"])


def test_curvature_errors():
    with pytest.raises(HnfError, match="shapes"):
        curvature_rre(np.zeros(3), np.zeros(4))
    with pytest.raises(HnfError, match="ground-truth curvature"):
        curvature_rre(np.zeros(2), np.array([0.0, np.nan]))
