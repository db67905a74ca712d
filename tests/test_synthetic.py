import math

import pytest
import torch

from torchbtf.data import SyntheticTruth, sampling, synthetic_btf, synthetic_btf_groups
from torchbtf.data.synthetic import (
    height_gradients,
    normals_from_height,
    parallax_coordinates,
    render_btf,
    synthetic_height,
)

A = sampling.ubo81()
SMALL = A[[0, 3, 9, 22, 45, 70]]  # theta 0, 15, 30, 45, 60, 75


def test_shapes_types_and_determinism():
    btf, truth = synthetic_btf(SMALL, size=24, seed=3)
    assert isinstance(truth, SyntheticTruth)
    assert btf.shape == (6, 6, 3, 24, 24) and btf.dtype == torch.uint8 and btf.encoding == "srgb"
    assert truth.height.shape == (24, 24) and truth.normals.shape == (3, 24, 24)
    assert truth.albedo.shape == (3, 24, 24)
    assert all(t.dtype == torch.float32 for t in (truth.height, truth.normals, truth.albedo))
    again, truth2 = synthetic_btf(SMALL, size=24, seed=3)
    assert torch.equal(btf.images, again.images) and torch.equal(truth.height, truth2.height)
    other, _ = synthetic_btf(SMALL, size=24, seed=4)
    assert not torch.equal(btf.images, other.images)
    g = torch.Generator().manual_seed(3)
    via_gen, _ = synthetic_btf(SMALL, size=24, generator=g)
    assert torch.equal(via_gen.images, btf.images)
    with pytest.raises(dataclasses_error()):
        truth.height = truth.height  # frozen


def dataclasses_error():
    import dataclasses
    return dataclasses.FrozenInstanceError


def test_flat_lambertian_follows_cosine_law_exactly():
    btf, truth = synthetic_btf(SMALL, size=16, relief=0.0, specular=0.0, encoding="linear")
    assert float(truth.height.abs().max()) == 0.0
    cos = torch.cos(torch.deg2rad(SMALL[:, 0])).float()
    for v in range(6):  # parallax and shadows are on, but a flat surface has neither
        stack = btf.view_stack(v)
        expect = truth.albedo.unsqueeze(0) * cos.view(-1, 1, 1, 1)
        assert torch.allclose(stack, expect, atol=1e-6, rtol=0)


def test_lambertian_option_is_exact_photometric_ground_truth():
    btf, truth = synthetic_btf(A, size=20, seed=1, shadows=False, specular=0.0, encoding="linear")
    # View 0 is theta_v = 0: each pixel sees its own texel.
    lv = sampling.to_vectors(A).float()
    expect = truth.albedo.unsqueeze(0) * torch.einsum("lk,khw->lhw", lv, truth.normals).clamp(min=0).unsqueeze(1)
    assert torch.allclose(btf.view_stack(0), expect, atol=1e-6, rtol=0)
    assert torch.allclose(truth.shading(), expect, atol=1e-7)
    # Without parallax every view shows the same Lambertian images.
    flat, truth_f = synthetic_btf(SMALL, size=20, seed=1, shadows=False, specular=0.0, encoding="linear",
                                  parallax=False)
    for v in range(6):
        assert torch.allclose(flat.view_stack(v), truth_f.shading(), atol=1e-6, rtol=0)


def test_normals_are_those_of_the_height_field():
    h = synthetic_height(32, seed=5, relief=3.0).double()
    n = normals_from_height(h)
    assert torch.allclose(n.norm(dim=0), torch.ones(32, 32, dtype=torch.float64), atol=1e-12)
    assert bool((n[2] > 0).all())
    p, q = height_gradients(h)
    # Frankot-Chellappa from these gradients gives the height back (spectral consistency).
    fr = 2 * math.pi * torch.fft.fftfreq(32, dtype=torch.float64).view(-1, 1)
    fc = 2 * math.pi * torch.fft.fftfreq(32, dtype=torch.float64).view(1, -1)
    fr[16] = 0
    fc[0, 16] = 0
    P, Q = torch.fft.fft2(-n[0] / n[2]), torch.fft.fft2(-n[1] / n[2])
    denom = fc**2 + fr**2
    denom[denom == 0] = 1  # the mean and the zeroed Nyquist bins
    Z = -1j * (fc * P - fr * Q) / denom  # q = -dh/drow, hence the sign on the row term
    Z[0, 0] = 0
    rec = torch.fft.ifft2(Z).real
    band = h - h.mean()
    # Only the Nyquist lines are lost; the height is band-limited so they carry almost nothing.
    assert float((rec - band).abs().max()) < 2e-3 * float(h.max() - h.min())
    # And they agree with finite differences in the CONVENTIONS.md frame (y up = -row).
    dcol = (torch.roll(h, -1, 1) - torch.roll(h, 1, 1)) / 2
    drow = (torch.roll(h, -1, 0) - torch.roll(h, 1, 0)) / 2
    def corr(a, b):
        a, b = a - a.mean(), b - b.mean()
        return float((a * b).sum() / (a.norm() * b.norm()))
    # Central differences damp the finest detail, so compare shape (correlation) and sign.
    assert corr(p, dcol) > 0.95 and corr(q, -drow) > 0.95


def bump(size=33, height=4.0, radius=4.0):
    r = torch.arange(size, dtype=torch.float64)
    c = size // 2
    return height * torch.exp(-((r.view(-1, 1) - c) ** 2 + (r.view(1, -1) - c) ** 2) / (2 * radius**2))


def test_bump_shading_moves_with_the_light():
    h = bump()
    c = 16
    lights = torch.tensor([[45.0, 0.0], [45.0, 90.0], [45.0, 180.0], [45.0, 270.0]], dtype=torch.float64)
    albedo = torch.full((1, 33, 33), 0.5, dtype=torch.float64)
    btf, _ = synthetic_btf(views=A[:1], lights=lights, height=h, albedo=albedo, specular=0.0,
                           shadows=False, encoding="linear")
    x = btf.view_stack(0)[:, 0]  # (4, H, W)
    flat = 0.5 * math.cos(math.radians(45))
    # Brighter than a flat surface on the side facing the light, darker on the far side.
    right, left = x[:, c, c + 3], x[:, c, c - 3]
    up, down = x[:, c - 3, c], x[:, c + 3, c]
    assert right[0] > flat + 0.05 and left[0] < flat - 0.05  # phi = 0 lights from +x (right)
    assert up[1] > flat + 0.05 and down[1] < flat - 0.05  # phi = 90 lights from +y (up = -row)
    assert left[2] > flat + 0.05 and right[2] < flat - 0.05
    assert down[3] > flat + 0.05 and up[3] < flat - 0.05
    # Brightness-weighted centroid of the excess moves with the light.
    ex = (x - flat).clamp(min=0)
    cols = torch.arange(33.0)
    mc = (ex.sum(1) * cols).sum(-1) / ex.sum((1, 2))
    assert mc[0] > c + 1 and mc[2] < c - 1


def test_cast_shadows_fall_away_from_the_light():
    h = bump(height=6.0, radius=3.0)
    lights = torch.tensor([[75.0, 0.0]], dtype=torch.float64)
    albedo = torch.full((1, 33, 33), 0.5, dtype=torch.float64)
    kw = {"views": A[:1], "lights": lights, "height": h, "albedo": albedo, "specular": 0.0, "encoding": "linear"}
    lit, _ = synthetic_btf(shadows=False, **kw)
    sh, _ = synthetic_btf(shadows=True, **kw)
    a, b = lit.get(0, 0)[0], sh.get(0, 0)[0]
    assert bool((b <= a + 1e-6).all())  # shadows only darken
    # Light from +x at 75 degrees: the bump shadows the ground to its left (small columns).
    assert float(b[16, 4:9].mean()) < 0.2 * float(a[16, 4:9].mean())
    assert torch.allclose(b[16, 19:24], a[16, 19:24], atol=1e-6)  # lit side untouched
    assert torch.allclose(b[0:4], a[0:4], atol=1e-6)  # rows far from the bump are untouched


def test_parallax_finds_the_surface_along_the_view_ray():
    h = bump().float()
    rr, cc = parallax_coordinates(h, 60.0, 30.0)
    tan = math.tan(math.radians(60))
    dcol = cc - torch.arange(33.0).view(1, -1)
    drow = rr - torch.arange(33.0).view(-1, 1)
    z = dcol / (tan * math.cos(math.radians(30)))
    assert torch.allclose(-drow / (tan * math.sin(math.radians(30))), z, atol=1e-4)
    from torchbtf.data.synthetic import _sample
    hs = _sample(h.unsqueeze(0), rr, cc)[0]
    assert float((hs - z).abs().max()) < 0.02  # the found point lies on the surface
    # The top of the bump appears displaced away from the camera.
    btf, _ = synthetic_btf(views=torch.tensor([[60.0, 0.0]]), lights=A[:1], height=bump().double(),
                           albedo=torch.full((1, 33, 33), 0.5, dtype=torch.float64), specular=0.0,
                           shadows=False, encoding="linear")
    x = btf.get(0, 0)[0]
    assert int(x[16].argmax()) < 16 - 3


def test_groups_are_balanced_and_distinct():
    btf, truth = synthetic_btf_groups(3, SMALL, size=16, seed=2)
    assert truth.groups.shape == (6, 6) and truth.num_groups == 3
    assert sorted(torch.bincount(truth.groups.flatten()).tolist()) == [12, 12, 12]
    assert truth.group_albedo.shape == (3, 3, 16, 16)
    assert torch.equal(truth.group_albedo[0], truth.albedo)
    # Mean chromaticity (colour independent of brightness) separates the groups.
    chrom = torch.stack([btf.get(v, l).mean((1, 2)) for v in range(6) for l in range(6)])
    chrom = chrom / chrom.sum(1, keepdim=True).clamp(min=1e-6)
    lab = truth.groups.flatten()
    centres = torch.stack([chrom[lab == g].mean(0) for g in range(3)])
    nearest = torch.cdist(chrom, centres).argmin(1)
    lit = torch.stack([btf.get(v, l).mean() for v in range(6) for l in range(6)]) > 0.01
    assert float((nearest[lit] == lab[lit]).float().mean()) > 0.95
    table = torch.zeros(6, 6, dtype=torch.long)
    table[:, 3:] = 1
    _, t2 = synthetic_btf(SMALL, size=16, groups=table)
    assert torch.equal(t2.groups, table)


def test_srgb_is_the_encoded_linear_rendering():
    lin, _ = synthetic_btf(SMALL, size=16, seed=7, encoding="linear")
    enc, _ = synthetic_btf(SMALL, size=16, seed=7, encoding="srgb")
    from torchbtf.data import linear_to_srgb
    expect = torch.round(linear_to_srgb(lin.images.double()) * 255)
    assert float((expect - enc.images.double()).abs().max()) <= 1.0
    assert float((expect - enc.images.double()).abs().mean()) < 0.01


def test_full_ubo81_small_and_looks_textured():
    btf, _ = synthetic_btf(size=12, seed=0)
    assert btf.shape == (81, 81, 3, 12, 12)
    x = btf.get(0, 0)
    assert float(x.std()) > 0.01  # a textured material, not a flat colour
    r, g, b = x.mean((1, 2)).tolist()
    assert r > g > b  # the default material is a warm brown
    one, _ = synthetic_btf(A[:3], size=12, channels=1)
    assert one.shape[2] == 1
    half, _ = synthetic_btf(A[:3], size=12, encoding="linear", dtype=torch.float16)
    assert half.dtype == torch.float16


def test_render_btf_direct_and_errors():
    img = render_btf(torch.zeros(8, 8), torch.full((3, 8, 8), 0.5), A[:4], A[:4], encoding="linear",
                     specular=0.0)
    assert abs(float(img[0, 1, 0, 0, 0]) - 0.5 * math.cos(math.radians(15))) < 1e-6
    with pytest.raises(ValueError, match="encoding"):
        synthetic_btf(SMALL, size=8, encoding="hdr")
    with pytest.raises(ValueError, match="size"):
        synthetic_btf(SMALL, size=2)
    with pytest.raises(ValueError, match="theta"):
        synthetic_btf(torch.tensor([[90.0, 0.0]]), size=8)
    with pytest.raises(ValueError, match="groups"):
        synthetic_btf(SMALL, size=8, groups=torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="albedo"):
        synthetic_btf(SMALL, size=8, albedo=torch.zeros(3, 4, 4))
    with pytest.raises(ValueError, match="roughness"):
        synthetic_btf(SMALL, size=8, roughness=0.0)
