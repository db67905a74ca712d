"""The whole BTF-SAR model on a small synthetic BTF."""
import os
import zipfile

import numpy as np
import pytest
import torch

from torchbtf import BTFSAR
from torchbtf.data import sampling, synthetic_btf
from torchbtf.metrics import fidelity_report


@pytest.fixture(scope="module")
def btf():
    return synthetic_btf(sampling=sampling.hemisphere([0, 30, 60], [1, 4, 6]), size=48, seed=0)[0]


@pytest.fixture(scope="module")
def model(btf):
    return BTFSAR(n_clusters=5, levels=2, periodic=True, progress=False).fit(btf, generator=torch.Generator().manual_seed(0))


def test_fit_tables_and_shapes(model, btf):
    assert model.labels.shape == (11, 11)
    assert model.representatives.shape == (5, 2)
    assert set(model.labels.unique().tolist()) == set(range(5))
    # Each representative belongs to its own cluster.
    for k, (v, l) in enumerate(model.representatives.tolist()):
        assert int(model.labels[v, l]) == k
    assert model.height_map().shape == (48, 48)
    assert model.height_map((100, 70)).shape == (100, 70)
    n = model.normal_map((64, 64))
    assert n.shape == (3, 64, 64) and torch.allclose(n.norm(dim=0), torch.ones(64, 64), atol=1e-5)


def test_synthesis_any_size_direction_and_determinism(model, btf):
    g = lambda: torch.Generator().manual_seed(3)
    a = model.synthesize(30, 90, 0, 0, size=(96, 80), generator=g())
    b = model.synthesize(30, 90, 0, 0, size=(96, 80), generator=g())
    assert a.shape == (3, 96, 80) and torch.equal(a, b)
    assert float(a.min()) >= 0 and float(a.max()) <= 1
    # Batched queries.
    batch = model.synthesize(torch.tensor([0.0, 60.0]), torch.tensor([0.0, 180.0]), 0.0, 0.0, size=(32, 32), generator=g())
    assert batch.shape == (2, 3, 32, 32)
    # The synthesis of a measured direction has the measured image's mean colour.
    v, l = 0, 5
    ti, pi, tv, pv = btf.pair_angles(v, l)
    syn = model.synthesize(ti, pi, tv, pv, size=(48, 48), generator=g())
    k = int(model.labels[v, l])
    rv, rl = model.representatives[k].tolist()
    rep = btf.get(rv, rl, linear=False)
    assert torch.allclose(syn.mean((1, 2)), rep.mean((1, 2)), atol=0.03)


def test_unmeasured_directions_blend(model):
    clusters, weights = model.blend_weights(20.0, 45.0, 10.0, 10.0)
    assert float(weights.sum()) == pytest.approx(1.0) and (weights > 0).all()
    assert len(clusters) >= 1
    # An exactly measured pair gets all the weight on its own cluster.
    ti, pi = model.light_angles[3].tolist()
    tv, pv = model.view_angles[0].tolist()
    c, w = model.blend_weights(ti, pi, tv, pv)
    assert c.tolist() == [int(model.labels[0, 3])] and w.tolist() == [1.0]
    img = model.synthesize(20.0, 45.0, 10.0, 10.0, size=(32, 32), generator=torch.Generator().manual_seed(0),
                           interpolation="blend")
    assert img.shape == (3, 32, 32) and torch.isfinite(img).all()


def test_only_the_needed_cluster_and_levels_are_computed(model):
    model.reset_counters()
    k = int(model.cluster_of(30, 0, 0, 0)[0])
    model.synthesize(30, 0, 0, 0, size=(64, 64), generator=torch.Generator().manual_seed(0))
    assert model.counters["clusters_synthesized"] == {(k, (64, 64), 0)}
    small = model.synthesize_cluster(k, (64, 64), skip_levels=1)
    assert small.shape == (3, 32, 32)


def test_bump_shading_follows_the_light(model):
    g = lambda: torch.Generator().manual_seed(0)
    flat = model.synthesize(45, 0, 0, 0, size=(48, 48), generator=g())
    bumped = model.synthesize(45, 0, 0, 0, size=(48, 48), generator=g(), shading="bump")
    assert not torch.allclose(flat, bumped)
    # Relative Lambert: brightness ratio follows n·l / l_z per pixel.
    n = model.normal_map((48, 48))
    light = sampling.to_vectors(torch.tensor([[45.0, 0.0]]))[0].float()
    shade = (n * light[:, None, None]).sum(0).clamp_min(0) / light[2]
    lit = shade > 1.1
    dark = shade < 0.9
    assert float(bumped[:, lit].mean()) > float(bumped[:, dark].mean())


def test_save_load_round_trip_is_bit_exact(model, tmp_path, btf):
    path = model.save(tmp_path / "m.npz")
    loaded = BTFSAR.load(path)
    assert torch.equal(loaded.labels, model.labels)
    assert torch.equal(loaded.height_tile, model.height_tile)
    for a, b in zip(model.params.levels, loaded.params.levels):
        assert torch.equal(a.coef, b.coef) and torch.equal(a.sigma2, b.sigma2) and a.support == b.support
    g = lambda: torch.Generator().manual_seed(5)
    assert torch.equal(model.synthesize(60, 0, 30, 90, size=(40, 40), generator=g()),
                       loaded.synthesize(60, 0, 30, 90, size=(40, 40), generator=g()))
    # Compression ratio from real byte counts.
    size = os.path.getsize(path)
    assert model.compression_ratio(btf, path) == pytest.approx(btf.nbytes_stored / size)
    assert model.nbytes() == size
    # No pickle inside: plain arrays only.
    with np.load(path, allow_pickle=False) as z:
        assert "meta" in z.files


def test_bad_model_files(model, tmp_path):
    path = model.save(tmp_path / "m.npz")
    data = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        BTFSAR.load(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a readable torchbtf model"):
        BTFSAR.load(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError):
        BTFSAR.load(tmp_path / "missing.npz")
    # Wrong version.
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    import json
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta["version"] = 99
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v99.npz", **arrays)
    with pytest.raises(ValueError, match="format version 99"):
        BTFSAR.load(tmp_path / "v99.npz")
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as zf:
        zf.writestr("x.npy", b"")
    with pytest.raises(ValueError):
        BTFSAR.load(tmp_path / "other.npz")


def test_failed_save_keeps_the_earlier_file(model, tmp_path, monkeypatch):
    path = model.save(tmp_path / "m.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        model.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]


def test_fidelity_report_runs(model, btf):
    rep = fidelity_report(model, btf, generator=torch.Generator().manual_seed(0), n_pairs=4)
    assert "median" in str(rep)


def test_errors(btf):
    with pytest.raises(ValueError, match="n_clusters"):
        BTFSAR(n_clusters=0)
    with pytest.raises(ValueError, match="factor"):
        BTFSAR(factor="ar")
    with pytest.raises(RuntimeError, match="not fitted"):
        BTFSAR().synthesize(0, 0, 0, 0)
    with pytest.raises(ValueError, match="exceeds"):
        BTFSAR(n_clusters=500, progress=False).fit(btf)
    with pytest.raises(TypeError, match="torchbtf.BTF"):
        BTFSAR(progress=False).fit(torch.rand(2, 2, 3, 8, 8))
    with pytest.raises(ValueError, match="too small"):
        BTFSAR(n_clusters=2, levels=4, progress=False).fit(btf.subset(views=[0, 1], lights=[0, 1]))


def test_damaged_member_and_bad_metadata_are_clear_errors(model, tmp_path):
    from torchbtf.cli import main

    path = model.save(tmp_path / "m.npz")
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("p:level0.coef.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for k in range(start + 4, start + min(info.compress_size, 40)):
        data[k] ^= 0xFF
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="corrupt"):
        BTFSAR.load(bad)
    assert main(["info", str(bad)]) == 2
    # Metadata without a required key.
    import json
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    del meta["levels"]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tmp_path / "nokey.npz", **arrays)
    with pytest.raises(ValueError, match="incomplete"):
        BTFSAR.load(tmp_path / "nokey.npz")


def test_blend_consumes_the_callers_generator_like_one_draw(model):
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    model.synthesize(20.0, 45.0, 10.0, 10.0, size=(24, 24), generator=g1, interpolation="blend")
    model.synthesize(20.0, 45.0, 10.0, 10.0, size=(24, 24), generator=g2)
    assert torch.equal(g1.get_state(), g2.get_state())


def test_noise_kind_is_kept_by_the_file_and_chooses_the_draw(model, tmp_path):
    import copy

    from torchbtf.models.spectral import DEFAULT_NOISE

    assert model.noise_kind == DEFAULT_NOISE == "phase"
    gauss = copy.copy(model)
    gauss.noise_kind, gauss._multiscale = "gaussian", None  # the same params, Gaussian draws
    g = lambda: torch.Generator().manual_seed(2)
    a = model.synthesize(60, 0, 30, 90, size=(40, 40), generator=g())
    b = gauss.synthesize(60, 0, 30, 90, size=(40, 40), generator=g())
    assert a.shape == b.shape and not torch.equal(a, b)
    loaded = BTFSAR.load(gauss.save(tmp_path / "g.npz"))
    assert loaded.noise_kind == "gaussian"
    assert torch.equal(loaded.synthesize(60, 0, 30, 90, size=(40, 40), generator=g()), b)
    with pytest.raises(ValueError, match="noise_kind must be one of"):
        BTFSAR(noise_kind="blue")
