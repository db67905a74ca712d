"""The image roller: patch search, minimum-error cuts, tiling to any size, seam statistics."""
from __future__ import annotations

import itertools
import math

import pytest
import torch

from torchbtf.data.synthetic import synthetic_height
from torchbtf.roller import Roller, boundary_gradient_ratio, cyclic_min_path


def smooth_noise(h: int, w: int, ell: float, gen: torch.Generator) -> torch.Tensor:
    """Gaussian-filtered white noise on an h x w torus, unit variance."""
    x = torch.randn(h, w, generator=gen, dtype=torch.float64)
    fr = torch.fft.fftfreq(h, dtype=torch.float64)[:, None]
    fc = torch.fft.fftfreq(w, dtype=torch.float64)[None, :]
    x = torch.fft.ifft2(torch.fft.fft2(x) * torch.exp(-((fr**2 + fc**2) * (2 * math.pi * ell) ** 2) / 2)).real
    return x / x.std()


@pytest.fixture(scope="module")
def quasi_periodic():
    """A stack of 3 registered images with a hidden 37 x 41 period, cropped off-period, plus noise."""
    g = torch.Generator().manual_seed(0)
    cell = smooth_noise(37, 41, 2.0, g)
    big = cell.repeat(4, 4)[5:105, 7:117]
    tex = big + 0.05 * torch.randn(big.shape, generator=g, dtype=torch.float64)
    return torch.stack([tex, tex**2, torch.tanh(tex)])[:, None].float()  # (3, 1, 100, 110)


@pytest.fixture(scope="module")
def fitted(quasi_periodic):
    return Roller().fit(quasi_periodic)


def test_finds_the_hidden_period(fitted):
    _, _, h, w = fitted.box
    assert (h, w) == (74, 82)  # twice the period: the largest multiple inside 100 - 12 x 110 - 13
    assert fitted.overlap_px == 12
    assert fitted.error < 0.01  # only the 5 % noise differs (measured 0.0034)
    assert fitted.cut_cols.shape == (h,) and fitted.cut_rows.shape == (w,)
    assert fitted.mask_cols.shape == (h, 12) and fitted.mask_rows.shape == (12, w)
    # The cuts are connected paths, closed on the torus.
    for cut in (fitted.cut_cols, fitted.cut_rows):
        steps = (cut.roll(-1) - cut).abs()
        assert int(steps.max()) <= 1


def test_tiles_to_odd_sizes_and_is_periodic(fitted, quasi_periodic):
    _, _, h, w = fitted.box
    out = fitted.tile((211, 307))
    assert out.shape == (3, 1, 211, 307) and out.dtype == quasi_periodic.dtype
    assert torch.equal(out[..., :h, :], out[..., h:2 * h, :])
    assert torch.equal(out[..., :, :w], out[..., :, w:2 * w])
    single = fitted.tile((13, 7), stack=quasi_periodic[1])  # (C, H, W) in, (C, ...) out
    assert single.shape == (1, 13, 7)
    assert torch.equal(single, out[1, :, :13, :7])
    # Every output pixel is a pixel of the input (hard cut): the same gather for every image.
    rows, cols = fitted.indices((211, 307))
    assert torch.equal(out, quasi_periodic[..., rows, cols])
    shifted = fitted.tile((20, 30), offset=(5, 9))
    assert torch.equal(shifted, out[..., 5:25, 9:39])


def test_no_visible_seam(fitted, quasi_periodic):
    _, _, h, w = fitted.box
    out = fitted.tile((2 * h + 1, 2 * w + 1))
    seam = fitted.seam_statistic()  # every pair that is not a neighbour pair of the input
    grid = boundary_gradient_ratio(out, (h, w))  # pairs across the tile grid lines
    naive = boundary_gradient_ratio(quasi_periodic.repeat(1, 1, 2, 2), (100, 110))
    # Measured: seam 0.61, grid 0.93, naive repetition 10.5.
    assert seam <= 1.10
    assert 0.90 <= grid <= 1.10
    assert naive >= 3.0


def test_same_cut_for_every_image(fitted, quasi_periodic):
    other = torch.rand(5, 2, 100, 110, generator=torch.Generator().manual_seed(3))
    out = fitted.tile((50, 60), stack=other)
    rows, cols = fitted.indices((50, 60))
    assert torch.equal(out, other[..., rows, cols])
    u8 = (other * 255).to(torch.uint8)
    assert torch.equal(fitted.tile((50, 60), stack=u8), u8[..., rows, cols])
    with pytest.raises(ValueError, match="fitted on"):
        fitted.tile((10, 10), stack=torch.zeros(1, 1, 99, 110))


def test_random_texture_improves_on_naive_tiling():
    # No exact repeat exists in a smooth random field: the cut is visible, but far less than an edge.
    g = torch.Generator().manual_seed(1)
    tex = smooth_noise(192, 192, 3.0, g)[:96, :96].float()[None]
    roll = Roller().fit(tex)
    seam = roll.seam_statistic()
    naive = boundary_gradient_ratio(tex.repeat(1, 2, 2), (96, 96))
    assert seam < naive / 5  # measured 2.7 vs 22
    feathered = Roller(feather=0.5).fit(tex)
    assert feathered.box == roll.box
    assert feathered.seam_statistic() < seam  # blending lowers the seam jump (below interior: blur)
    out = feathered.tile((50, 70))
    assert torch.allclose(feathered.weights.sum(0), torch.ones(()), atol=1e-6)
    const = torch.full((1, 96, 96), 0.25)
    assert torch.allclose(feathered.tile((50, 70), stack=const), torch.full((1, 50, 70), 0.25))
    assert out.shape == (1, 50, 70)


def test_wrap_on_a_toroidal_sample_keeps_the_whole_torus():
    hgt = synthetic_height(64, seed=0).float()[None]
    roll = Roller(wrap=True).fit(hgt)
    assert roll.box[2:] == (64, 64) and roll.error < 1e-9
    assert torch.equal(roll.tile((128, 192)), hgt.repeat(1, 2, 3).roll((-roll.box[0], -roll.box[1]), (1, 2)))


def test_coarse_to_fine_search_matches_the_full_search(quasi_periodic):
    full = Roller().fit(quasi_periodic)
    coarse = Roller(coarse_max=32, max_candidates=8).fit(quasi_periodic)
    assert coarse.error <= full.error + 0.01
    assert coarse.box[2:] == full.box[2:]


def test_cyclic_min_path_is_optimal():
    g = torch.Generator().manual_seed(5)
    for _ in range(5):
        err = torch.rand(6, 4, generator=g, dtype=torch.float64)
        best = math.inf
        for path in itertools.product(range(4), repeat=6):
            if all(abs(path[i] - path[(i + 1) % 6]) <= 1 for i in range(6)):
                best = min(best, sum(float(err[i, j]) for i, j in enumerate(path)))
        got = cyclic_min_path(err)
        assert all(abs(int(got[i]) - int(got[(i + 1) % 6])) <= 1 for i in range(6))
        assert float(err[torch.arange(6), got].sum()) == pytest.approx(best, abs=1e-12)


def test_validation():
    with pytest.raises(ValueError, match="fraction"):
        Roller(overlap=0.7)
    with pytest.raises(TypeError, match="overlap"):
        Roller(overlap="8")
    with pytest.raises(ValueError, match="smallest patch"):
        Roller(overlap=30, min_size=(20, 20)).fit(torch.rand(1, 64, 64))
    with pytest.raises(RuntimeError, match="not fitted"):
        Roller().tile(10)
    with pytest.raises(ValueError, match=r"\(N, C, H, W\)"):
        Roller().fit(torch.rand(64, 64))
    with pytest.raises(ValueError, match="feather"):
        Roller(overlap=4, feather=6).fit(torch.rand(1, 32, 32))
