"""Tests of torchbtf.segment: Lab cumulative-histogram features, K-means segmentation, suggest_clusters."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.color import linear_rgb_to_rgb, rgb_to_linear_rgb
from skimage.color import rgb2lab
from sklearn.metrics import adjusted_rand_score

from torchbtf.segment import (
    LAB_RANGES,
    Segmentation,
    _cumulative_histograms,
    eigen_energy,
    lab_cumulative_histograms,
    segment,
    suggest_clusters,
    to_lab,
)


def _groups_tensor(num_groups: int, per_group: int, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Images (N, 3, size, size) sRGB in [0, 1] from ``num_groups`` reflectance groups.

    Each group has its own albedo colour and texture contrast; each image is that albedo
    times a random shading factor in [0.7, 1.0] (an illumination change) plus pixel noise.
    Returns (images, group of each image), images shuffled.
    """
    g = torch.Generator().manual_seed(seed)
    colors = torch.tensor(
        [[0.8, 0.2, 0.15], [0.15, 0.6, 0.2], [0.2, 0.25, 0.8], [0.7, 0.7, 0.65], [0.5, 0.3, 0.6]]
    )[:num_groups]
    contrast = torch.tensor([0.05, 0.12, 0.08, 0.2, 0.1])[:num_groups]
    groups = torch.arange(num_groups).repeat_interleave(per_group)
    groups = groups[torch.randperm(groups.numel(), generator=g)]
    n = groups.numel()
    shade = 0.7 + 0.3 * torch.rand(n, 1, 1, 1, generator=g)
    tex = 1.0 + contrast[groups].view(n, 1, 1, 1) * torch.randn(n, 1, size, size, generator=g)
    lin = (colors[groups].view(n, 3, 1, 1) * shade * tex).clamp(0.0, 1.0)
    return linear_rgb_to_rgb(lin), groups


# ----------------------------------------------------------------------------- features


def test_to_lab_matches_skimage_for_srgb_and_linear() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 5, 7, generator=g, dtype=torch.float64)
    ref = rgb2lab(x.permute(0, 2, 3, 1).numpy())  # skimage: sRGB input
    lab = to_lab(x).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(lab, ref, atol=2e-3)
    # The same colours given as linear RGB must give the same Lab.
    lab_lin = to_lab(rgb_to_linear_rgb(x), linear=True).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(lab_lin, ref, atol=2e-3)
    # uint8 is 8-bit sRGB.
    u8 = (x * 255).round().to(torch.uint8)
    torch.testing.assert_close(to_lab(u8), to_lab((u8.double() / 255).float()), atol=1e-4, rtol=0)
    # Grey input gives the L channel of the equal-RGB colour.
    grey = x[:, :1]
    torch.testing.assert_close(to_lab(grey), to_lab(grey.expand(-1, 3, -1, -1))[:, :1])


def test_cumulative_histograms_match_direct_count() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.rand(4, 3, 9, 11, generator=g)
    edges = torch.tensor([[10.0, 30.0, 50.0, 70.0], [-20.0, 0.0, 5.0, 40.0], [-50.0, -10.0, 0.0, 30.0]])
    feats = lab_cumulative_histograms(x, edges)
    assert feats.shape == (4, 12) and feats.dtype == torch.float32
    lab = rgb2lab(x.permute(0, 2, 3, 1).double().numpy()).reshape(4, -1, 3)
    ref = np.stack([(lab[:, :, c, None] < edges[c].numpy()).mean(axis=1) for c in range(3)], axis=1)
    np.testing.assert_allclose(feats.view(4, 3, 4).numpy(), ref, atol=1e-6)


def test_uniform_fast_path_equals_bucketize() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.rand(6, 3, 16, 16, generator=g)
    edges = torch.stack([torch.linspace(lo, hi, 513, dtype=torch.float64)[1:-1] for lo, hi in LAB_RANGES])
    fast = _cumulative_histograms(x, edges, False, uniform=True)
    slow = _cumulative_histograms(x, edges, False, uniform=False)
    # Identical up to values falling exactly on an edge (float rounding): at most 1 pixel in 256.
    assert (fast - slow).abs().max().item() <= 1.0 / 256 + 1e-7


def test_subsampled_uint8_codes_read_as_words_equal_the_byte_gather() -> None:
    from torchbtf.segment import _linear_planes, _strided_codes

    g = torch.Generator().manual_seed(5)
    big = torch.randint(0, 256, (5, 3, 64, 96), dtype=torch.uint8, generator=g)
    fast = [big[:, :, ::4, ::4], big[1:4, :, 2::4, ::8], big[:, :, ::8, ::8], big[:, 1:2, ::4, ::4]]
    slow = [big[:, :, ::3, ::3], big[:, :, 1::4, 3::4], big, big[:, :, ::4, 93::4]]  # the byte path
    for v in fast + slow:
        codes = _strided_codes(v)
        assert (codes is not None) == any(v is f for f in fast), (v.shape, v.stride(), v.storage_offset())
        want = v.transpose(0, 1).reshape(v.shape[1], -1).int()
        if codes is not None:
            assert torch.equal(codes.view_as(want), want)
        for linear in (False, True):
            assert torch.equal(_linear_planes(v, linear), _linear_planes(v.contiguous(), linear))


# ----------------------------------------------------------------------------- segmentation


def test_segment_recovers_groups_of_tensor_btf() -> None:
    imgs, groups = _groups_tensor(4, 30, 24, seed=3)
    seg = segment(imgs, n_clusters=4, bins=16, generator=torch.Generator().manual_seed(0))
    assert isinstance(seg, Segmentation)
    assert seg.labels.shape == (120,) and seg.labels.dtype == torch.long
    assert adjusted_rand_score(groups.numpy(), seg.labels.numpy()) == 1.0
    assert seg.centers.shape == (4, 48) and seg.features.shape == (120, 48)
    assert repr(seg).startswith("Segmentation(grid=(120,), n_clusters=4")
    assert seg.edges.shape == (3, 16) and seg.sizes.tolist() == torch.bincount(seg.labels).tolist()
    assert seg.representatives.shape == (4, 1)
    # Canonical numbering: by first occurrence.
    first = [int(torch.nonzero(seg.labels == k)[0]) for k in range(4)]
    assert first == sorted(first) and first[0] == 0
    # Each representative is the member nearest to its centre.
    for k in range(4):
        members = torch.nonzero(seg.labels == k).flatten()
        d = torch.cdist(seg.features[members].double(), seg.centers[k : k + 1].double()).flatten()
        assert int(seg.representatives[k, 0]) == int(members[d.argmin()])
        assert int(seg.cluster_of(int(seg.representatives[k, 0]))) == k
    # predict on the training images gives back the labels; inertia is the K-means objective.
    torch.testing.assert_close(seg.predict(imgs), seg.labels)
    inertia = ((seg.features.double() - seg.centers.double()[seg.labels]) ** 2).sum().item()
    assert seg.inertia == pytest.approx(inertia, rel=1e-4)


def test_segment_5d_grid_cluster_of_and_members() -> None:
    imgs, groups = _groups_tensor(3, 12, 16, seed=4)
    grid = imgs.view(6, 6, 3, 16, 16)
    seg = segment(grid, n_clusters=3, bins=8, generator=torch.Generator().manual_seed(0))
    assert seg.labels.shape == (6, 6) and seg.grid == (6, 6)
    assert adjusted_rand_score(groups.numpy(), seg.labels.flatten().numpy()) == 1.0
    v = torch.tensor([0, 5, 3])
    lt = torch.tensor([1, 2, 5])
    assert seg.cluster_of(v, lt).tolist() == seg.labels[v, lt].tolist()
    assert int(seg.cluster_of(2, 4)) == int(seg.labels[2, 4])
    for k in range(3):
        m = seg.members(k)
        assert m.shape[1] == 2 and bool((seg.labels[m[:, 0], m[:, 1]] == k).all())
        r = seg.representatives[k]
        assert int(seg.labels[r[0], r[1]]) == k
    flat = seg.representative_flat
    assert flat.tolist() == (seg.representatives[:, 0] * 6 + seg.representatives[:, 1]).tolist()


def test_segment_deterministic_by_generator_and_leaves_global_rng() -> None:
    imgs, _ = _groups_tensor(5, 16, 16, seed=5)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    a = segment(imgs, n_clusters=7, generator=torch.Generator().manual_seed(42))
    b = segment(imgs, n_clusters=7, generator=torch.Generator().manual_seed(42))
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a.labels, b.labels) and torch.equal(a.centers, b.centers)
    assert torch.equal(a.representatives, b.representatives) and a.inertia == b.inertia


def test_segment_linear_and_uint8_encodings_agree() -> None:
    imgs, groups = _groups_tensor(3, 10, 16, seed=6)
    u8 = (imgs * 255).round().to(torch.uint8)
    srgb = u8.float() / 255
    lin = rgb_to_linear_rgb(srgb)
    s_u8 = segment(u8, n_clusters=3, generator=torch.Generator().manual_seed(0))
    s_lin = segment(lin, n_clusters=3, encoding="linear", generator=torch.Generator().manual_seed(0))
    s_srgb = segment(srgb, n_clusters=3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(s_u8.features, s_srgb.features)
    # Linear values round-trip through the sRGB curve: features differ at most by a pixel
    # landing on the other side of an edge.
    assert (s_lin.features - s_srgb.features).abs().max().item() <= 2.0 / 256
    assert torch.equal(s_lin.labels, s_srgb.labels)
    assert adjusted_rand_score(groups.numpy(), s_lin.labels.numpy()) == 1.0
    # Feeding linear values as if sRGB would be wrong: the features then differ clearly.
    wrong = segment(lin, n_clusters=3, generator=torch.Generator().manual_seed(0))
    assert (wrong.features - s_srgb.features).abs().max().item() > 0.2


def test_segment_range_and_given_edges() -> None:
    imgs, groups = _groups_tensor(3, 10, 16, seed=7)
    seg = segment(imgs, n_clusters=3, bins=10, edges="range", generator=torch.Generator().manual_seed(0))
    expect = torch.stack([torch.linspace(lo, hi, 12)[1:-1] for lo, hi in LAB_RANGES])
    torch.testing.assert_close(seg.edges, expect)
    assert adjusted_rand_score(groups.numpy(), seg.labels.numpy()) == 1.0
    given = segment(imgs, n_clusters=3, edges=seg.edges, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(given.features, seg.features)
    torch.testing.assert_close(given.features, lab_cumulative_histograms(imgs, seg.edges))


def test_data_driven_edges_follow_pooled_distribution() -> None:
    g = torch.Generator().manual_seed(8)
    imgs = torch.rand(30, 3, 16, 16, generator=g)  # a continuous spread of Lab values
    seg = segment(imgs, n_clusters=3, bins=9, edges="quantile", generator=g)
    pooled = seg.features.view(-1, 3, 9).mean(dim=0)  # pooled CDF at the chosen thresholds
    levels = torch.arange(1, 10) / 10.0
    # Each threshold is the first fine edge (512 cells) where the pooled CDF reaches k/10.
    assert bool((pooled >= levels - 1e-6).all()) and (pooled - levels).max().item() < 0.02
    # Adaptive: evenly spaced (on the fine grid) from the pooled 0.1 % to the 99.9 % point.
    ada = segment(imgs, n_clusters=3, bins=9, generator=g)
    steps = ada.edges.diff(dim=1)
    fine = torch.tensor([(hi - lo) / 512 for lo, hi in LAB_RANGES]).view(3, 1)
    assert (steps - steps.mean(dim=1, keepdim=True)).abs().max().item() <= fine.max().item() + 1e-4
    ends = ada.features.view(-1, 3, 9).mean(dim=0)[:, [0, -1]]
    assert bool((ends[:, 0] >= 1e-3 - 1e-6).all()) and bool((ends[:, 0] < 0.02).all())
    assert bool((ends[:, 1] >= 0.999 - 1e-6).all())


def test_segment_btf_object_and_synthetic_groups() -> None:
    data = pytest.importorskip("torchbtf.data")
    a = data.sampling.ubo81()
    # 19 directions with theta <= 60 degrees (grazing light makes all materials dark alike).
    samp = a[a[:, 0] <= 60][::3]
    btf, truth = data.synthetic_btf_groups(4, samp, size=24, seed=0)
    seg = segment(btf, n_clusters=4, batch_size=100, generator=torch.Generator().manual_seed(0))
    assert seg.labels.shape == (btf.num_views, btf.num_lights)
    assert seg.representatives.shape == (4, 2)
    ari = adjusted_rand_score(truth.groups.flatten().numpy(), seg.labels.flatten().numpy())
    # Measured: 1.0 for data seeds 0..2 x generator seeds 0..4. (With the theta = 75 degree
    # directions included it drops to about 0.86: grazing images of all materials look alike.)
    assert ari >= 0.95, ari
    # The BTF object and its tensor (values as encoded) give the same segmentation.
    seg_t = segment(btf.to_tensor(linear=False), n_clusters=4, generator=torch.Generator().manual_seed(0))
    assert torch.equal(seg_t.labels, seg.labels)
    # A linear BTF: its encoding is honoured (features equal up to edge rounding).
    lin = data.BTF(btf.to_tensor(linear=True), btf.view_angles, btf.light_angles, encoding="linear")
    seg_l = segment(lin, n_clusters=4, generator=torch.Generator().manual_seed(0))
    assert (seg_l.features - seg.features).abs().max().item() <= 3.0 / 576
    with pytest.raises(ValueError, match="contradicts"):
        segment(btf, n_clusters=4, encoding="linear")


def test_pixel_subsampling_keeps_the_segmentation() -> None:
    data = pytest.importorskip("torchbtf.data")
    a = data.sampling.ubo81()
    samp = a[a[:, 0] <= 60][::3]
    btf, _ = data.synthetic_btf_groups(4, samp, size=64, seed=1)
    full = segment(btf, n_clusters=4, max_pixels=None, generator=torch.Generator().manual_seed(0))
    sub = segment(btf, n_clusters=4, max_pixels=1024, generator=torch.Generator().manual_seed(0))  # stride 2
    assert adjusted_rand_score(full.labels.flatten().numpy(), sub.labels.flatten().numpy()) >= 0.95
    # Cumulative fractions from a 1024-pixel sample have std <= 0.5 / sqrt(1024) = 0.016; over
    # 96 bins x 361 images the largest deviation stays below ~6 std = 0.1.
    assert float((full.features - sub.features).abs().max()) < 0.1
    with pytest.raises(ValueError, match="max_pixels"):
        segment(btf, n_clusters=4, max_pixels=0)


def test_kmeans_matches_scikit_learn_and_is_reproducible() -> None:
    """The torch K-means (k-means++ seeding, Lloyd with Hamerly bounds) against scikit-learn's
    KMeans on overlapping Gaussian blobs: best-of-10 inertia within 1 % (measured: equal to
    1e-13 relative), labels a Lloyd fixed point, and the same result for the same generator state."""
    from sklearn.cluster import KMeans

    from torchbtf.segment import _kmeans

    g = torch.Generator().manual_seed(11)
    centres = torch.randn(8, 24, generator=g, dtype=torch.float64)
    x = centres[torch.randint(0, 8, (1500,), generator=g)] + 0.6 * torch.randn(1500, 24, generator=g, dtype=torch.float64)
    labels, c, dist, inertia = _kmeans(x, 8, 10, 300, torch.Generator().manual_seed(0))
    ref = KMeans(8, n_init=10, random_state=0).fit(x.numpy())
    assert inertia <= ref.inertia_ * 1.01, (inertia, ref.inertia_)
    assert inertia == pytest.approx(float(((x - c[labels]) ** 2).sum()), rel=1e-9)
    assert torch.equal(labels, torch.cdist(x, c).argmin(1))  # every point at its nearest centre
    means = torch.stack([x[labels == k].mean(0) for k in range(8)])
    assert float((means - c).abs().max()) < 1e-3  # centres are their members' means (to tol)
    torch.testing.assert_close(dist, torch.cdist(x, c), atol=1e-6, rtol=0)
    again = _kmeans(x, 8, 10, 300, torch.Generator().manual_seed(0))
    assert torch.equal(again[0], labels) and torch.equal(again[1], c) and again[3] == inertia


def test_segment_many_images_batched() -> None:
    # 6561 images (a Bonn-size grid) of 8x8: exercises the batched path end to end.
    g = torch.Generator().manual_seed(9)
    groups = torch.randint(0, 3, (6561,), generator=g)
    base = torch.tensor([[0.2, 0.2, 0.2], [0.5, 0.3, 0.3], [0.3, 0.3, 0.7]])
    imgs = (base[groups].view(-1, 3, 1, 1) + 0.05 * torch.randn(6561, 3, 8, 8, generator=g)).clamp(0, 1)
    seg = segment(imgs.view(81, 81, 3, 8, 8), n_clusters=3, n_init=2, generator=g)
    assert adjusted_rand_score(groups.numpy(), seg.labels.flatten().numpy()) == 1.0


# ----------------------------------------------------------------------------- suggest_clusters


def test_suggest_clusters_counts_groups() -> None:
    g = torch.Generator().manual_seed(10)
    for k in (2, 3, 5):
        base = torch.rand(k, 3, 12, 12, generator=g)
        imgs = base.repeat_interleave(8, 0) + 0.01 * torch.rand(8 * k, 3, 12, 12, generator=g)
        assert suggest_clusters(imgs, energy=0.95, size=6) == k
    const = torch.full((10, 3, 8, 8), 0.4)
    assert suggest_clusters(const) == 1
    energy = eigen_energy(imgs, size=6)
    assert energy.dtype == torch.float64 and energy.shape == (min(40, 108),)
    assert bool((energy.diff() >= -1e-12).all()) and energy[-1].item() == pytest.approx(1.0)
    # Uncentred: the mean image alone carries most of the energy of these positive images.
    assert eigen_energy(imgs, size=6, center=False)[0].item() > 0.7


def test_suggest_clusters_btf_object() -> None:
    data = pytest.importorskip("torchbtf.data")
    imgs, _ = _groups_tensor(3, 12, 16, seed=11)
    btf = data.BTF(imgs.view(6, 6, 3, 16, 16), data.sampling.ubo81()[:6], data.sampling.ubo81()[:6])
    assert suggest_clusters(btf, size=8) == suggest_clusters(imgs.view(6, 6, 3, 16, 16), size=8)
    torch.testing.assert_close(eigen_energy(btf, size=8), eigen_energy(imgs, size=8))


# ----------------------------------------------------------------------------- errors


def test_errors() -> None:
    imgs, _ = _groups_tensor(2, 4, 8, seed=12)
    with pytest.raises(ValueError, match="exceeds"):
        segment(imgs, n_clusters=9)
    with pytest.raises(ValueError, match="n_clusters"):
        segment(imgs, n_clusters=0)
    with pytest.raises(ValueError, match="bins"):
        segment(imgs, n_clusters=2, bins=0)
    with pytest.raises(ValueError, match="edges"):
        segment(imgs, n_clusters=2, edges="log")
    with pytest.raises(ValueError, match=r"edges must have shape \(3, bins\)"):
        segment(imgs, n_clusters=2, edges=torch.zeros(2, 4))
    with pytest.raises(ValueError, match="non-decreasing"):
        segment(imgs, n_clusters=2, edges=torch.tensor([[1.0, 0.0]] * 3))
    with pytest.raises(ValueError, match=r"\(N, C, H, W\) or \(V, L, C, H, W\)"):
        segment(imgs[0], n_clusters=2)
    with pytest.raises(ValueError, match="C in"):
        segment(imgs[:, :2], n_clusters=2)
    with pytest.raises(TypeError, match="BTF or an image tensor"):
        segment(imgs.numpy(), n_clusters=2)
    with pytest.raises(TypeError, match="uint8 or floating"):
        segment(imgs.long(), n_clusters=2)
    bad = imgs.clone()
    bad[1, 0, 2, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        segment(bad, n_clusters=2)
    with pytest.raises(ValueError, match="encoding"):
        segment(imgs, n_clusters=2, encoding="rgb")
    with pytest.raises(ValueError, match="batch_size"):
        segment(imgs, n_clusters=2, batch_size=0)
    # Identical images cannot form more clusters than distinct features.
    with pytest.raises(ValueError, match="distinct"):
        segment(imgs[:1].expand(6, -1, -1, -1), n_clusters=3)
    seg = segment(imgs, n_clusters=2, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="needs 1 indices"):
        seg.cluster_of(0, 0)
    with pytest.raises(ValueError, match="out of range"):
        seg.cluster_of(8)
    with pytest.raises(TypeError, match="integer"):
        seg.cluster_of(1.5)
    with pytest.raises(ValueError, match="cluster index"):
        seg.members(2)
    with pytest.raises(ValueError, match="energy"):
        suggest_clusters(imgs, energy=0.0)
    with pytest.raises(ValueError, match="size"):
        eigen_energy(imgs, size=0)
    with pytest.raises(ValueError, match="linear=True needs float"):
        to_lab((imgs * 255).to(torch.uint8), linear=True)
