import math

import pytest
import torch

from torchbtf.data import sampling


def test_ubo81_rings_and_spacing():
    a = sampling.ubo81()
    assert a.shape == (81, 2) and a.dtype == torch.float64
    for theta, n in [(0, 1), (15, 6), (30, 12), (45, 18), (60, 20), (75, 24)]:
        ring = a[a[:, 0] == theta]
        assert ring.shape[0] == n
        expect = torch.arange(n, dtype=torch.float64) * 360.0 / n
        assert torch.allclose(ring[:, 1], expect, atol=1e-12)


def test_ubo151_rings():
    a = sampling.ubo151()
    assert a.shape == (151, 2)
    thetas = [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75]
    counts = [1, 6, 12, 12, 12, 18, 18, 24, 24, 24]
    for theta, n in zip(thetas, counts):
        assert int((a[:, 0] == theta).sum()) == n
    assert sorted(set(a[:, 0].tolist())) == thetas


def test_vectors_follow_the_frame():
    a = torch.tensor([[0.0, 0.0], [90.0, 0.0], [90.0, 90.0], [60.0, 180.0]], dtype=torch.float64)
    v = sampling.to_vectors(a)
    expect = torch.tensor([[0, 0, 1], [1, 0, 0], [0, 1, 0], [-math.sqrt(3) / 2, 0, 0.5]], dtype=torch.float64)
    assert torch.allclose(v, expect, atol=1e-12)


def test_round_trip_angles_vectors():
    a = sampling.ubo151()
    v = sampling.to_vectors(a)
    assert torch.allclose(torch.linalg.vector_norm(v, dim=-1), torch.ones(151, dtype=torch.float64), atol=1e-12)
    b = sampling.from_vectors(v)
    assert torch.allclose(b, a, atol=1e-9)
    # Unnormalised vectors and batch dims are fine.
    b2 = sampling.from_vectors(3.0 * v.view(151, 1, 3))
    assert b2.shape == (151, 1, 2) and torch.allclose(b2[:, 0], a, atol=1e-9)


def test_angular_distance_and_nearest():
    d = sampling.angular_distance(torch.tensor([45.0, 0.0]), torch.tensor([45.0, 180.0]))
    assert abs(float(d) - 90.0) < 1e-9
    d0 = sampling.angular_distance(torch.tensor([10.0, 5.0]), torch.tensor([10.0, 5.0]))
    assert float(d0) < 1e-6
    q = torch.tensor([[14.0, 2.0], [74.0, 359.0], [1.0, 200.0]], dtype=torch.float64)
    idx = sampling.nearest_direction(q, sampling.ubo81())
    assert idx.tolist() == [1, 57, 0]


def test_bad_inputs():
    with pytest.raises(ValueError, match="shape"):
        sampling.to_vectors(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="zero vector"):
        sampling.from_vectors(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="outside"):
        sampling.hemisphere([95.0], [3])
    with pytest.raises(ValueError, match="at least one"):
        sampling.hemisphere([10.0], [0])
