"""Collision core (hnf_cli.applications.collisions): exact rebound with exact normals,
the expected angle with a perturbed normal, contact finding and the random trials."""

from __future__ import annotations

import math

import pytest
import torch

from hnf_cli.applications import collisions as col
from hnf_cli.geometry.shapes import Sphere


def _rotate_about(axis: torch.Tensor, v: torch.Tensor, degrees: float) -> torch.Tensor:
    """Rotate rows of ``v`` about unit ``axis`` rows by ``degrees`` (Rodrigues)."""
    a = math.radians(degrees)
    return (v * math.cos(a) + torch.cross(axis, v, dim=-1) * math.sin(a)
            + axis * (axis * v).sum(-1, keepdim=True) * (1 - math.cos(a)))


def test_one_head_on_collision_with_exact_normals_rebounds_exactly():
    sphere = Sphere(0.5)
    trials = col.random_trials(1, seed=3)
    r = torch.full((1,), 0.5, dtype=torch.float64)
    result = col.simulate_collisions(lambda p: sphere.normals(p.double()), trials, r, r)
    ca, cb = trials.correct_rebound()
    torch.testing.assert_close(result.v_a, ca, atol=1e-6, rtol=0)  # float32 contact points
    torch.testing.assert_close(result.v_b, cb, atol=1e-6, rtol=0)
    assert float(result.angles.max()) < 1e-4


def test_collide_exchanges_normal_velocities_and_conserves_energy():
    d = torch.tensor([[0.6, 0.8, 0.0]], dtype=torch.float64)
    va, vb = 1.3 * d, -0.7 * d
    out_a, out_b = col.collide(va, vb, d)
    torch.testing.assert_close(out_a, -0.7 * d)
    torch.testing.assert_close(out_b, 1.3 * d)
    n = torch.nn.functional.normalize(torch.tensor([[0.5, 0.9, 0.2]], dtype=torch.float64), dim=-1)
    out_a, out_b = col.collide(va, vb, n)
    torch.testing.assert_close(out_a + out_b, va + vb)  # momentum
    torch.testing.assert_close((out_a**2).sum() + (out_b**2).sum(), (va**2).sum() + (vb**2).sum())  # energy


@pytest.mark.parametrize("theta", [0.5, 3.0, 10.0])
def test_a_normal_tilted_by_theta_turns_an_equal_speed_rebound_by_two_theta(theta):
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    axis = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    n = _rotate_about(axis, d, theta)
    va, vb = col.collide(d, -d, n)
    torch.testing.assert_close(col.angle_deg(va, -d), torch.full((2,), 2 * theta, dtype=torch.float64))
    torch.testing.assert_close(col.angle_deg(vb, d), torch.full((2,), 2 * theta, dtype=torch.float64))


def test_simulated_trials_with_perturbed_normals_give_the_expected_error():
    """Both bodies' normals tilted by theta the same way (in the world frame) tilt the
    contact normal by theta; at equal speeds each rebound is off by 2 theta."""
    sphere, theta = Sphere(0.5), 4.0
    trials = col.random_trials(256, seed=0, speed_range=(1.0, 1.0))
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(256, 3)
    # A's local normal, rotated in the world about z by +theta, and B's by the same rotation
    tilt_a = col.to_local(trials.rot_a, z)
    tilt_b = col.to_local(trials.rot_b, z)
    tilts = torch.cat([tilt_a, tilt_b])

    def tilted(p: torch.Tensor) -> torch.Tensor:
        return _rotate_about(tilts, sphere.normals(p.double()), theta)

    r = torch.full((256,), 0.5, dtype=torch.float64)
    result = col.simulate_collisions(tilted, trials, r, r)
    torch.testing.assert_close(result.angles, torch.full((256, 2), 2 * theta, dtype=torch.float64),
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(result.normal_error, torch.full((256, 2), theta, dtype=torch.float64),
                               atol=1e-4, rtol=0)
    assert result.summary()["mean_angle_deg"] == pytest.approx(2 * theta, abs=1e-4)


def test_random_trials_are_planar_head_on_and_orthonormal():
    trials = col.random_trials(500, seed=1)
    torch.testing.assert_close(trials.direction.norm(dim=1), torch.ones(500, dtype=torch.float64))
    assert float(trials.direction[:, 2].abs().max()) == 0.0
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    for rot in (trials.rot_a, trials.rot_b):
        torch.testing.assert_close(rot.transpose(1, 2) @ rot, eye)
        torch.testing.assert_close(torch.linalg.det(rot), torch.ones(500, dtype=torch.float64))
    assert float(trials.speed_a.min()) >= 0.5 and float(trials.speed_b.max()) <= 1.5
    again = col.random_trials(500, seed=1)
    torch.testing.assert_close(again.rot_b, trials.rot_b)


def test_contact_distance_finds_the_surface_along_a_ray():
    sphere = Sphere(0.5)
    u = torch.nn.functional.normalize(torch.randn(100, 3, generator=torch.Generator().manual_seed(0),
                                                  dtype=torch.float64), dim=-1)
    t = col.contact_distance(sphere.sdf, u)
    torch.testing.assert_close(t, torch.full((100,), 0.5, dtype=torch.float64), atol=1e-6, rtol=0)


def test_a_tiny_trained_sphere_field_collides_with_small_error():
    """The whole pipeline on a tiny hash-grid field (seconds): contact radius near 0.5,
    finite rebounds, and polyfit normals at least as good as a loose bound."""
    from hnf_cli.operators import gradient

    field, summary = col.train_sphere_field("ngp", steps=150, batch=2048, pool_size=2**14, seed=0,
                                            levels=4, log2_table_size=12, min_res=8, max_res=32, hidden=32)
    assert summary["sdf_mae_holdout"] < 0.05
    trials = col.random_trials(64, seed=2)
    ra = col.contact_distance(field, col.to_local(trials.rot_a, trials.direction))
    rb = col.contact_distance(field, col.to_local(trials.rot_b, -trials.direction))
    assert float((ra - 0.5).abs().max()) < 0.05 and float((rb - 0.5).abs().max()) < 0.05
    result = col.simulate_collisions(lambda p: gradient(field, p, "polyfit", sigma=0.05, k=32, seed=0),
                                     trials, ra, rb)
    assert torch.isfinite(result.angles).all()
    assert result.summary()["mean_angle_deg"] < 20.0
    paths = col.trajectories(trials, result.v_a, result.v_b, ra, rb)
    torch.testing.assert_close(paths["before_a"][:, -1], paths["after_a"][:, 0])
