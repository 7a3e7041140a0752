"""Image gradients (paper appendix B.2): the core of examples/image_gradients.py."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hnf_cli.applications.image import (
    BUNDLED_IMAGES,
    ImageFitConfig,
    field_gradient_image,
    field_image,
    fit_image_field,
    gradient_reference,
    interior_mask,
    load_image,
    pixel_centres,
    pixel_size,
    psnr,
    sample_image,
    sobel_gradient,
    weighted_angle_error_deg,
)
from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "image_gradients.py"


def _ramp(shape: tuple[int, int], a: float, b: float, c: float = 0.3):
    """The field f(x, y) = c + a x + b y and its image at the pixel centres."""

    def field(p: torch.Tensor) -> torch.Tensor:
        return c + a * p[:, 0] + b * p[:, 1]

    return field, field_image(field, shape)


def test_pixel_centres_layout():
    pts = pixel_centres((3, 4)).reshape(3, 4, 2)
    # x runs along the columns, y along the rows; centres of 2/W x 2/H pixels
    assert torch.allclose(pts[0, :, 0], torch.tensor([-0.75, -0.25, 0.25, 0.75]))
    assert torch.allclose(pts[:, 0, 1], torch.tensor([-2 / 3, 0.0, 2 / 3]))
    assert torch.all(pts[:, :, 0] == pts[0, :, 0]) and torch.all(pts[:, :, 1] == pts[:, :1, 1])
    assert pixel_size((3, 4)) == (0.5, 2 / 3)


def test_sobel_matches_ramp_and_field_gradient():
    """On a linear ramp (non-square image, different slopes) the Sobel gradient is the
    analytic one in the interior, in the field's units and axis order, and equals the
    field's own autodiff gradient through the same pixel layout."""
    shape, a, b = (20, 30), 0.4, -0.25
    field, image = _ramp(shape, a, b)
    # the image really is the ramp along columns (x) and rows (y)
    assert image[0, 1] - image[0, 0] == pytest.approx(a * 2 / 30)
    assert image[1, 0] - image[0, 0] == pytest.approx(b * 2 / 20)
    sobel = sobel_gradient(image)
    inside = interior_mask(shape)
    assert sobel.shape == (*shape, 2)
    np.testing.assert_allclose(sobel[inside], np.broadcast_to([a, b], (inside.sum(), 2)), atol=1e-6)
    ad = field_gradient_image(field, shape, "ad")
    np.testing.assert_allclose(ad[inside], sobel[inside], atol=1e-5)
    assert weighted_angle_error_deg(ad, sobel, inside) < 1e-3
    # the border is padded by repetition: there the Sobel slope is off, hence the mask
    assert not np.allclose(sobel[0, 5], [a, b], atol=1e-3)


def test_sample_image_bilinear():
    image = torch.tensor([[0.0, 1.0], [2.0, 3.0]])
    centres = pixel_centres((2, 2))
    assert torch.allclose(sample_image(image, centres), image.reshape(-1))
    mid = torch.tensor([[0.0, 0.0], [0.0, -0.5], [-1.0, -1.0]])  # centre; top edge midpoint; clamped corner
    assert torch.allclose(sample_image(image, mid), torch.tensor([1.5, 0.5, 0.0]))


def test_weighted_angle_metric_known_vectors():
    ref = np.array([[1.0, 0.0], [0.0, 3.0], [0.0, 0.0], [2.0, 0.0]])
    pred = np.array([[5.0, 0.0], [1.0, 0.0], [1.0, 1.0], [-1.0, 0.0]])
    # angles 0, 90, (zero reference: no weight), 180 with weights 1, 3, 0, 2
    assert weighted_angle_error_deg(pred, ref) == pytest.approx((0 + 3 * 90 + 2 * 180) / 6)
    mask = np.array([True, True, True, False])
    assert weighted_angle_error_deg(pred, ref, mask) == pytest.approx(3 * 90 / 4)
    bad = pred.copy()
    bad[0] = [np.nan, 0.0]
    assert weighted_angle_error_deg(bad, ref, mask) == pytest.approx((180 + 3 * 90) / 4)
    assert weighted_angle_error_deg(ref, ref) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(HnfUsageError):
        weighted_angle_error_deg(pred, ref, np.array([False, False, True, False]))


def test_psnr():
    target = np.zeros((4, 4))
    assert psnr(target + 0.1, target) == pytest.approx(20.0)
    assert psnr(target, target) == math.inf


def test_load_bundled_images():
    camera = load_image("camera")
    assert camera.shape == (512, 512) and camera.dtype == np.float64
    assert 0.0 <= camera.min() and camera.max() <= 1.0 and camera.max() > 0.9
    grey = load_image("astronaut-grey")
    assert grey.shape == (512, 512)
    assert "camera" in BUNDLED_IMAGES
    with pytest.raises(HnfUsageError):
        load_image("lena")


def test_gradient_reference_points_and_values():
    field, image = _ramp((16, 16), 0.5, 0.0)
    image = image.copy()
    image[:, 8:] = image[:, 8:9]  # right half flat: zero Sobel gradient there (inside)
    sobel = sobel_gradient(image)
    ref = gradient_reference(sobel, 50, seed=3, mask=interior_mask(image.shape))
    assert ref.points.shape == (50, 2) and ref.normals.shape == (50, 2)
    assert np.all(np.linalg.norm(ref.normals, axis=1) > 0)
    cols = np.rint((ref.points[:, 0].numpy() + 1) * 8 - 0.5).astype(int)
    rows = np.rint((ref.points[:, 1].numpy() + 1) * 8 - 0.5).astype(int)
    np.testing.assert_array_equal(sobel[rows, cols], ref.normals)
    assert rows.min() >= 1 and rows.max() <= 14 and cols.max() <= 8


def test_tiny_image_fit_raises_psnr():
    from skimage.transform import resize

    image = np.clip(resize(load_image("camera"), (32, 32), anti_aliasing=True), 0, 1)
    torch.manual_seed(0)
    field = HybridField(FieldConfig.preset("ngp", dim=2, levels=4, log2_table_size=10, min_res=4,
                                           max_res=64, hidden=16))
    before = psnr(field_image(field, image.shape), image)
    summary = fit_image_field(field, image, ImageFitConfig(steps=150, batch=1024, seed=0))
    assert summary["psnr"] == pytest.approx(psnr(field_image(field, image.shape), image))
    assert summary["psnr"] > before + 10 and summary["psnr"] > 24
    assert summary["losses"][-1] < summary["losses"][0] / 10
    # the fitted field's polyfit gradient follows the image's Sobel gradient (loosely)
    sobel = sobel_gradient(image)
    grad = field_gradient_image(field, image.shape, "polyfit", sigma=pixel_size(image.shape)[0] / 2, k=32,
                                sampler="shared", seed=0)
    assert weighted_angle_error_deg(grad, sobel, interior_mask(image.shape)) < 25


def test_fit_config_validation():
    with pytest.raises(HnfUsageError):
        ImageFitConfig(loss="l1").validated()
    with pytest.raises(HnfUsageError):
        ImageFitConfig(steps=0).validated()


@pytest.mark.slow
def test_example_quick_run(tmp_path):
    spec = importlib.util.spec_from_file_location("image_gradients_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    metrics = module.main(["--quick", "--out", str(tmp_path), "--steps", "80", "--finetune-steps", "20",
                           "--sweep-pixels", "256"])
    assert (tmp_path / "image-gradients.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["weighted_ang_deg"] == pytest.approx(metrics["weighted_ang_deg"])
    assert set(saved["weighted_ang_deg"]) == {"ad", "fd", "polyfit", "ad_finetuned"}
    assert all(0 <= v < 90 for v in saved["weighted_ang_deg"].values())
    assert saved["psnr"]["pre"] > 20 and saved["psnr"]["post"] > 20
