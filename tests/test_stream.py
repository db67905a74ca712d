"""TextureStream: per-sample determinism, sharding over workers/ranks, sources, errors."""
from __future__ import annotations

import math
import multiprocessing as mp
import os

import pytest
import torch
from torch.utils.data import DataLoader

import torchbtf.models.sar as sar_module
from torchbtf import SAREstimator, SARSynthesizer, Support
from torchbtf.data import sampling
from torchbtf.data.stream import TextureStream, sample_seeds, shard_indices
from torchbtf.models.car import CAREstimator, CARSynthesizer
from torchbtf.models.gmrf import GMRFEstimator, GMRFSynthesizer
from torchbtf.textures import builtin_texture

SIZE = (12, 10)


@pytest.fixture(scope="module")
def sar_params():
    """Three SAR entries (wood crops and a smoothed random field), float32."""
    wood = builtin_texture(size=48)
    g = torch.Generator().manual_seed(3)
    noise = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 50, 50, generator=g), 3, 1)
    x = torch.cat([wood[..., :32, :32], wood[..., 16:48, 16:48], noise[..., :32, :32]])
    return SAREstimator(Support.nearest(3, planes=3), stabilize=True)(x)


class FakeModel:
    """The whole-model interface (BTFSAR-like): clusters are bins of theta_i; seeded noise textures."""

    def __init__(self, channels: int = 3):
        self.channels = channels
        self.n_clusters = 3
        self.view_angles = torch.tensor([[0.0, 0.0], [45.0, 0.0], [45.0, 180.0]], dtype=torch.float64)
        self.light_angles = torch.tensor([[0.0, 0.0], [30.0, 90.0], [60.0, 270.0], [75.0, 0.0]], dtype=torch.float64)
        self.calls = 0

    def cluster_of(self, theta_i, phi_i, theta_v, phi_v) -> torch.Tensor:
        ti = torch.as_tensor(theta_i, dtype=torch.float64).reshape(-1)
        return torch.bucketize(ti, torch.tensor([20.0, 50.0], dtype=torch.float64))

    def synthesize(self, theta_i, phi_i, theta_v, phi_v, size=(8, 8), generator=None, shading="none"):
        self.calls += 1
        k = int(self.cluster_of(theta_i, phi_i, theta_v, phi_v)[0])
        img = 0.1 * torch.rand(self.channels, *size, generator=generator) + 0.3 * k
        return img * 0.5 if shading == "bump" else img


def _collect(loader) -> dict[int, dict]:
    out = {}
    for batch in loader:
        for j, i in enumerate(batch["index"].tolist()):
            assert i not in out, f"index {i} yielded twice"
            out[i] = {"image": batch["image"][j], "params_id": int(batch["params_id"][j]),
                      "model": int(batch["model"][j]), "directions": batch["directions"][j]}
    return out


# ---------------------------------------------------------------------------- determinism
def test_seeds_depend_on_base_seed_and_index():
    assert sample_seeds(0, 5) == sample_seeds(0, 5)
    seeds = {sample_seeds(b, i) for b in range(3) for i in range(50)}
    assert len(seeds) == 150
    assert all(0 <= s < 2 ** 64 for pair in seeds for s in pair)


class PlainSAR(SARSynthesizer):
    """A user-supplied synthesizer (a SARSynthesizer subclass): the stream calls it per sample."""


def test_sample_equals_synthesizer_draw(sar_params):
    """Sample i is the synthesizer's draw for the picked entry with the texture seed of (base_seed, i)."""
    ds = TextureStream((sar_params, PlainSAR()), size=SIZE, length=20, base_seed=7)
    syn = SARSynthesizer()
    picked = set()
    for i in range(8):
        s = ds.sample(i)
        b = s["params_id"]
        picked.add(b)
        ref = syn(sar_params.select(b), SIZE, generator=torch.Generator().manual_seed(sample_seeds(7, i)[1]))[0]
        torch.testing.assert_close(s["image"], ref, rtol=0, atol=1e-6)
        assert s["image"].shape == (3, *SIZE) and s["image"].dtype == torch.float32
        assert s["index"] == i and s["model"] == 0
        assert torch.isnan(s["directions"]).all()  # plain params: no directions
    assert len(picked) >= 2
    # The default synthesizer: another stream object with the same seed gives the same
    # content; another seed a different one.
    ds = TextureStream(sar_params, size=SIZE, base_seed=7)
    again = TextureStream(sar_params, size=SIZE, base_seed=7)
    assert torch.equal(again.sample(3)["image"], ds.sample(3)["image"])
    other = TextureStream(sar_params, size=SIZE, base_seed=8)
    assert (other.sample(3)["image"] - ds.sample(3)["image"]).abs().max() > 1e-3


@pytest.mark.parametrize("size,spectral", [((12, 10), "3d"), ((9, 7), "3d"), ((8, 5), "pca2d")])
def test_sar_samples_have_the_model_spectrum(size, spectral):
    """DFT-domain noise (SARSynthesizer's white_spectrum): the empirical power spectrum of the samples is H·W·S_t (params.spectral_density),
    in the interior and in the Hermitian-constrained columns 0 and W/2; the mean is exact (zero_mean)."""
    x = builtin_texture(size=32, dtype=torch.float64)
    p = SAREstimator(Support.nearest(3, planes=3), spectral=spectral, stabilize=True)(x)
    ds = TextureStream(p, size=size, base_seed=0, dtype=torch.float64)
    n = 3000
    y = torch.stack([ds.sample(i)["image"] for i in range(n)])  # (n, 3, H, W)
    torch.testing.assert_close(y.mean((-2, -1)), p.mean.expand(n, 3), rtol=0, atol=1e-12)
    H, W = size
    f = torch.fft.rfft2(y - p.mean[0][:, None, None])
    emp = torch.einsum("nihw,njhw->ijhw", f, f.conj()) / n  # cross-spectra too
    expect = p.spectral_density(size)[0] * H * W
    mask = torch.ones(H, W // 2 + 1, dtype=torch.bool)
    mask[0, 0] = False  # DC dropped (zero_mean)
    ratio = (emp.real[..., mask] / expect.real[..., mask])  # (3, 3, bins)
    diag = torch.diagonal(ratio, dim1=0, dim2=1)
    # Per bin the auto-spectrum ratio has s.e. 1/sqrt(n) ≈ 0.018 (real bins: 0.026).
    assert float((diag.mean() - 1).abs()) < 0.01
    assert float((diag - 1).abs().max()) < 0.15
    cols = [0] + ([W // 2] if W % 2 == 0 else [])
    edge = torch.diagonal(emp.real[..., 1:, cols] / expect.real[..., 1:, cols], dim1=0, dim2=1)
    assert float((edge.mean() - 1).abs()) < 0.03
    # Cross-spectra (3D model: correlated planes): within 0.1 of the auto-spectra scale.
    scale = torch.sqrt(torch.diagonal(expect.real, dim1=0, dim2=1)[..., None] * torch.diagonal(expect.real, dim1=0, dim2=1)[..., None, :])
    off = (emp - expect).abs().permute(2, 3, 0, 1)[mask] / scale[mask]
    assert float(off.max()) < 0.2


def test_iteration_order_and_dtype(sar_params):
    ds = TextureStream(sar_params, size=SIZE, length=5, base_seed=1, dtype=torch.float64)
    items = list(ds)
    assert [s["index"] for s in items] == [0, 1, 2, 3, 4]
    assert len(ds) == 5
    for s in items:
        assert s["image"].dtype == torch.float64
        assert torch.equal(s["image"], ds.sample(s["index"])["image"])


@pytest.mark.parametrize("workers", [0, 1, 2])
@pytest.mark.parametrize("batch_size", [1, 4])
def test_dataloader_workers_and_batches_give_the_same_samples(sar_params, workers, batch_size):
    n = 10
    ds = TextureStream([sar_params, FakeModel()], size=SIZE, length=n, base_seed=11)
    ref = {i: ds.sample(i) for i in range(n)}
    got = _collect(DataLoader(ds, batch_size=batch_size, num_workers=workers))
    assert sorted(got) == list(range(n))
    for i, s in got.items():
        torch.testing.assert_close(s["image"], ref[i]["image"], rtol=0, atol=1e-6)
        assert s["params_id"] == ref[i]["params_id"] and s["model"] == ref[i]["model"]
        torch.testing.assert_close(s["directions"], ref[i]["directions"], equal_nan=True, rtol=0, atol=0)


def test_rank_sharding_partitions_the_sequence(sar_params):
    n, world = 23, 3
    seen = []
    for r in range(world):
        ds = TextureStream(sar_params, size=(4, 4), length=n, rank=r, world_size=world)
        mine = [s["index"] for s in ds]
        assert len(mine) == len(ds) == len(range(r, n, world))
        assert all(i % world == r for i in mine)
        # Workers split the rank's share again, interleaved.
        parts = [list(ds.indices(w, 2)) for w in range(2)]
        assert sorted(parts[0] + parts[1]) == mine
        seen += mine
    assert sorted(seen) == list(range(n))
    assert list(shard_indices(0, 12, 1, 2, 1, 3)) == [3, 9]


def _dist_worker(rank: int, world: int, store: str, out: str, params) -> None:
    import torch.distributed as dist

    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        ds = TextureStream(params, size=SIZE, length=9, base_seed=5)  # rank read from torch.distributed
        got = _collect(DataLoader(ds, batch_size=2, num_workers=0))
        sizes = [None] * world
        dist.all_gather_object(sizes, len(got))  # the process group really communicates
        torch.save({"rank": ds.rank, "world": ds.world_size, "items": got, "sizes": sizes}, out)
    finally:
        dist.destroy_process_group()


def test_two_process_gloo_ranks_are_disjoint_and_match(sar_params, tmp_path):
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available")
    ctx = mp.get_context("fork")
    store = str(tmp_path / "store")
    outs = [str(tmp_path / f"rank{r}.pt") for r in range(2)]
    procs = [ctx.Process(target=_dist_worker, args=(r, 2, store, outs[r], sar_params)) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
    for p in procs:
        if p.is_alive():
            p.kill()
        assert p.exitcode == 0, f"rank process exited with {p.exitcode}"
    res = [torch.load(o, weights_only=False) for o in outs]
    assert [(r["rank"], r["world"]) for r in res] == [(0, 2), (1, 2)]
    idx = [set(r["items"]) for r in res]
    assert idx[0].isdisjoint(idx[1]) and sorted(idx[0] | idx[1]) == list(range(9))
    assert res[0]["sizes"] == [5, 4]
    single = TextureStream(sar_params, size=SIZE, length=9, base_seed=5)
    for r in res:
        for i, s in r["items"].items():
            torch.testing.assert_close(s["image"], single.sample(i)["image"], rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------- sources
def test_filters_are_cached_per_entry(sar_params, monkeypatch):
    """More entries than SARSynthesizer's default cache (8): still one filter build per entry."""
    g = torch.Generator().manual_seed(0)
    x = torch.nn.functional.avg_pool2d(torch.rand(10, 1, 18, 18, generator=g), 3, 1)
    params = SAREstimator(Support.nearest(2, planes=1), stabilize=True)(x)
    builds = []
    real = sar_module.sar_filter

    def counting(*args, **kwargs):
        builds.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(sar_module, "sar_filter", counting)
    ds = TextureStream(params, size=(8, 8), length=120)
    ids = {s["params_id"] for s in ds}
    assert ids == set(range(10))
    assert len(builds) == 10


def test_whole_model_directions_measured_uniform_and_table():
    model = FakeModel()
    ds = TextureStream(model, size=(6, 6), length=40, directions="measured")
    pairs = {tuple(r) for r in torch.cat([model.light_angles.repeat(3, 1),
                                           model.view_angles.repeat_interleave(4, 0)], 1).tolist()}
    drawn = set()
    for s in ds:
        d = tuple(s["directions"].tolist())
        assert d in pairs
        drawn.add(d)
        assert s["params_id"] == int(model.cluster_of(*d)[0])
        assert float(s["image"].min()) >= 0.3 * s["params_id"] - 1e-6  # the picked cluster's texture
    assert len(drawn) >= 8  # 12 pairs, 40 draws

    uni = TextureStream(model, size=(6, 6), length=400, directions="uniform")
    d = torch.stack([uni.sample(i)["directions"] for i in range(400)])
    th, ph = d[:, [0, 2]], d[:, [1, 3]]
    assert float(th.min()) >= 0 and float(th.max()) < 90 and float(ph.min()) >= 0 and float(ph.max()) < 360
    # Uniform in solid angle: cos θ ~ U(0, 1], mean 1/2 (400×2 draws: s.e. ≈ 0.01).
    assert abs(float(torch.cos(torch.deg2rad(th)).mean()) - 0.5) < 0.05

    table = torch.tensor([[10.0, 0.0, 0.0, 0.0], [70.0, 90.0, 30.0, 45.0]], dtype=torch.float64)
    tab = TextureStream(model, size=(6, 6), length=30, directions=table, synthesize_options={"shading": "bump"})
    rows = {tuple(tab.sample(i)["directions"].tolist()) for i in range(30)}
    assert rows == {tuple(r) for r in table.tolist()}
    assert float(tab.sample(0)["image"].max()) <= 0.5 * (0.1 + 0.3 * 2) + 1e-6  # options reach synthesize


def test_many_models_are_mixed_and_weighted(sar_params):
    x = builtin_texture(size=32)
    car = CAREstimator(stabilize=True)(x)
    gmrf = GMRFEstimator(stabilize=True)(x)
    ds = TextureStream([sar_params, car, (gmrf, GMRFSynthesizer()), FakeModel()], size=(8, 8), length=80)
    counts = [0] * 4
    for i in range(80):
        s = ds.sample(i)
        counts[s["model"]] += 1
        assert s["image"].shape == (3, 8, 8) and bool(torch.isfinite(s["image"]).all())
    assert min(counts) >= 8, counts  # uniform: 20 expected each
    # The CAR / GMRF samples are their synthesizers' draws.
    for i in range(80):
        s = ds.sample(i)
        if s["model"] in (1, 2):
            syn, p = (CARSynthesizer(), car) if s["model"] == 1 else (GMRFSynthesizer(), gmrf)
            ref = syn(p, (8, 8), generator=torch.Generator().manual_seed(sample_seeds(0, i)[1]))[0]
            torch.testing.assert_close(s["image"], ref, rtol=0, atol=1e-6)
    w = TextureStream([sar_params, car], size=(4, 4), weights=[0.0, 1.0])
    assert {w.sample(i)["model"] for i in range(20)} == {1}


def test_btfsar_integration():
    from torchbtf.btfsar import BTFSAR
    from torchbtf.data import synthetic_btf

    btf, _ = synthetic_btf(sampling=sampling.hemisphere([0, 45], [1, 4]), size=32, seed=0)
    model = BTFSAR(n_clusters=4, levels=2, progress=False).fit(btf)
    ds = TextureStream(model, size=(16, 16), length=6, base_seed=2)
    got = _collect(DataLoader(ds, batch_size=4, num_workers=0))
    assert sorted(got) == list(range(6))
    for i, s in got.items():
        d = s["directions"].tolist()
        assert s["params_id"] == int(model.cluster_of(*d)[0])
        ref = model.synthesize(*d, size=(16, 16), generator=torch.Generator().manual_seed(sample_seeds(2, i)[1]))
        torch.testing.assert_close(s["image"], ref, rtol=0, atol=1e-6)
        assert float(s["image"].min()) >= 0 and float(s["image"].max()) <= 1
    assert {k for k, _, _ in model.counters["clusters_synthesized"]} <= set(range(4))


# ---------------------------------------------------------------------------- errors
def test_bad_arguments_raise_clear_errors(sar_params):
    with pytest.raises(TypeError, match="models\\[0\\]"):
        TextureStream(object())
    with pytest.raises(ValueError, match="empty"):
        TextureStream([])
    with pytest.raises(ValueError, match="length"):
        TextureStream(sar_params, length=-1)
    with pytest.raises(ValueError, match="base_seed"):
        TextureStream(sar_params, base_seed=-3)
    with pytest.raises(ValueError, match="rank"):
        TextureStream(sar_params, rank=2, world_size=2)
    with pytest.raises(ValueError, match="world_size"):
        TextureStream(sar_params, rank=0, world_size=0)
    with pytest.raises(TypeError, match="dtype"):
        TextureStream(sar_params, dtype=torch.int64)
    with pytest.raises(ValueError, match="size"):
        TextureStream(sar_params, size=(0, 4))
    with pytest.raises(ValueError, match="weights"):
        TextureStream([sar_params, sar_params], weights=[1.0])
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        TextureStream(FakeModel(), directions=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="NaN"):
        TextureStream(FakeModel(), directions=torch.full((1, 4), math.nan))
    with pytest.raises(ValueError, match="theta"):
        TextureStream(FakeModel(), directions=torch.tensor([[95.0, 0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="directions"):
        TextureStream(FakeModel(), directions="everywhere")
    bare = FakeModel()
    del bare.view_angles
    with pytest.raises(ValueError, match="measured"):
        TextureStream(bare)
    assert TextureStream(bare, directions="uniform").sample(0)["image"].shape == (3, 256, 256)
    ds = TextureStream(sar_params, size=(4, 4), length=3)
    with pytest.raises(IndexError):
        ds.sample(3)
    with pytest.raises(IndexError):
        ds.sample(-1)
    with pytest.raises(TypeError, match="no len"):
        len(TextureStream(sar_params, size=(4, 4)))
    # Endless: iteration goes on past any length.
    it = iter(TextureStream(sar_params, size=(4, 4)))
    assert [next(it)["index"] for _ in range(3)] == [0, 1, 2]
