import os
import signal
import struct

import numpy as np
import pytest
import torch

from torchbtf.data import load_btf, sampling, save_btf, synthetic_btf
from torchbtf.data.dfmf import (
    COLOR_MODELS,
    HEADER_VERSIONS,
    SIGNATURE,
    DFMFError,
    DFMFSource,
    load_dfmf,
    read_dfmf_header,
    save_dfmf,
    write_dfmf,
)
from torchbtf.data.loaders import detect_layout

# Directions off the sampling grid's azimuth 0 so that phi wrapping and radians are exercised.
DIRS = torch.tensor([[0.0, 0.0], [23.5, 30.0], [60.0, 345.0], [75.0, 190.0]], dtype=torch.float64)
F16 = 2.0 ** -11  # float16 unit roundoff


@pytest.fixture(scope="module")
def btf():
    b, _ = synthetic_btf(views=DIRS[:3], lights=DIRS, size=(8, 12), encoding="linear", seed=3)
    return b


def _full_rank(b):
    V, L, _, H, W = b.shape
    return min(V * L, H * W)


# ----------------------------------------------------------------- independent reader: pysmtb
def _pysmtb_decode(meta, data, V, L):
    """Images (V, L, 3, H, W) from pysmtb's raw factors, with btflib's published colour formulas."""
    y = np.stack([np.asarray(u, np.float64) @ np.asarray(s, np.float64).T for u, s in zip(data.U, data.SxV)])
    yuv2rgb = np.array([[1, 0, 1.13983], [1, -0.39465, -0.5806], [1, 2.03211, 0]])
    assert meta.color_model == 1  # the round trip below writes YUV
    rgb = np.einsum("rc,cnp->nrp", yuv2rgb, y)
    return rgb.reshape(V, L, 3, meta.height, meta.width)


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32])
@pytest.mark.parametrize("version", HEADER_VERSIONS)
def test_round_trip_writer_torchbtf_pysmtb(btf, tmp_path, version, dtype):
    pysmtb_btf = pytest.importorskip("pysmtb.btf", reason="pysmtb (test extra 'validate') is not installed")
    path = tmp_path / f"v{version}.btf"
    save_dfmf(btf, path, components=_full_rank(btf), color_model="yuv", dtype=dtype, version=version,
              xml="<m/>", strings=("dome", "cam", "flash"), ppmm=12.5)
    ours = load_btf(path)
    V, L, _, H, W = btf.shape
    assert ours.is_lazy and ours.shape == btf.shape and ours.meta["header_version"] == version
    meta, data = pysmtb_btf.read_ubo_btf_dfmf(str(path))
    assert (meta.num_views, meta.num_lights, meta.width, meta.height, meta.num_channels) == (V, L, W, H, 3)
    assert meta.ppmm == pytest.approx(12.5) and meta.measurement_setup.rstrip(b"\0") == b"dome"
    assert meta.xml == (b"<m/>" if version >= 3 else "")
    # Angles: pysmtb gives unit vectors (views) and stereographic coordinates (lights).
    v3 = np.array(meta.views_3d)
    np.testing.assert_allclose(v3, sampling.to_vectors(ours.view_angles).numpy(), atol=1e-6)
    lv = sampling.to_vectors(ours.light_angles).numpy()
    stereo = lv[:, :2] / (1 + lv[:, 2:3])
    for v in range(V):
        np.testing.assert_allclose(meta.lights_2d[v], stereo, atol=1e-6)
    # ... and they are the directions that were written, in degrees, phi in [0, 360).
    torch.testing.assert_close(ours.view_angles, DIRS[:3], atol=1e-4, rtol=0)
    torch.testing.assert_close(ours.light_angles, DIRS, atol=1e-4, rtol=0)
    # Decoded pixels: torchbtf against pysmtb's factors, and both against the original BTF.
    theirs = _pysmtb_decode(meta, data, V, L)
    mine = ours.to_tensor().numpy()
    truth = btf.to_tensor().numpy()
    scale = np.abs(truth).max()
    assert np.abs(mine - theirs).max() <= 1e-5 * scale
    # Full rank: the only loss is the storage precision of the factors (float16: 3.5e-4 measured).
    tol = (2 * F16 if dtype == torch.float16 else 1e-6) * scale
    assert np.abs(mine - truth).max() <= tol
    assert np.abs(theirs - truth).max() <= tol
    if dtype == torch.float16:  # half storage really is the limit, not something coarser
        assert np.abs(mine - truth).max() > 1e-2 * tol


def test_pysmtb_reader_needs_no_colour_science():
    """The test extra installs pysmtb without its dependencies: its BTF reader needs numpy only."""
    import subprocess
    import sys

    pytest.importorskip("pysmtb.btf", reason="pysmtb (test extra 'validate') is not installed")
    code = "import sys, pysmtb.btf; print('colour' in sys.modules, 'click' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


# ----------------------------------------------------------------- our reader, all features
@pytest.mark.parametrize("model", sorted(COLOR_MODELS))
def test_colour_models_round_trip(btf, tmp_path, model):
    path = tmp_path / "m.btf"
    save_dfmf(btf, path, components=_full_rank(btf), color_model=model, dtype=torch.float64)
    got = load_dfmf(path)
    assert got.meta["color_model"] == COLOR_MODELS[model]
    truth = btf.to_tensor()
    err = float((got.to_tensor() - truth).abs().max())
    # Factors in float64, decoding in float32: float32 round-off, except model 10, which
    # stores chroma below DRR_EPS in magnitude as zero.
    assert err <= (3e-5 if model == 10 else 2e-6) * float(truth.abs().max()), err


@pytest.mark.parametrize("model", sorted(COLOR_MODELS))
def test_cpu_decoder_matches_the_torch_products(btf, tmp_path, monkeypatch, model):
    """The CPU decoder (numpy BLAS, column blocks, worker threads) against torch.mm, on every
    colour model, with ragged blocks and row chunks, several workers, the cosine flag, strides."""
    from torchbtf.data import dfmf

    path = tmp_path / "m.btf"
    save_dfmf(btf, path, components=[12, 5, 3], color_model=model, dtype=torch.float32, cosine=model in (1, 3, 9))
    monkeypatch.setattr(dfmf, "_BLOCK", 40)  # 96 pixels: blocks of 40, 40 and 16
    monkeypatch.setattr(dfmf, "_ROWS", 5)  # 12 images: chunks of 5, 5 and 2
    monkeypatch.setattr(dfmf, "_MIN_SPLIT", 0)
    ours, ref = DFMFSource(path), DFMFSource(path)
    ref.cpu_backend = "torch"
    k = torch.randperm(12, generator=torch.Generator().manual_seed(0))
    v, l = k // 4, k % 4
    for workers in (1, 3):  # the calling thread alone (torch's mix kernels), or 3 workers (numpy's)
        monkeypatch.setattr(dfmf, "_workers", lambda w=workers: w)
        for stride in (1, 3):
            want = ref.read_to(v, l, torch.device("cpu"), stride)
            got = ours.read_to(v, l, torch.device("cpu"), stride)
            assert got.shape == want.shape == (12, 3, -(-8 // stride), -(-12 // stride)) and got.is_contiguous()
            torch.testing.assert_close(got, want, atol=2e-6 * float(want.abs().max()), rtol=0)
    assert ("cpu", "n3") in ours._cache and ("cpu", "f") not in ours._cache  # torch.mm's factors unused


def test_cpu_results_are_reused_only_once_dropped(btf, tmp_path):
    path = tmp_path / "r.btf"
    save_dfmf(btf, path, components=6, dtype=torch.float32)
    src = DFMFSource(path)
    v, l, w = torch.tensor([0, 2, 1]), torch.tensor([3, 0, 1]), torch.tensor([1, 1, 2])
    a = src.read(v, l)
    first = a.clone()
    view = src.read(v, w)[1]  # a view keeps its whole batch alive
    kept = view.clone()
    b = src.read(w, l)
    assert len({a.data_ptr(), view.data_ptr() - view.storage_offset() * 4, b.data_ptr()}) == 3
    ptr = b.data_ptr()
    del b
    c = src.read(v, l)  # b's memory, b being gone: the same pixels as a fresh decode
    assert c.data_ptr() == ptr and torch.equal(c, first)
    assert src.read(v[:2], l[:2]).data_ptr() != ptr  # another shape: a fresh array
    assert torch.equal(a, first) and torch.equal(view, kept)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_worker_threads_are_made_anew_in_a_forked_child(btf, tmp_path, monkeypatch):
    """A DataLoader-style fork after a threaded decode: the child's pool has no threads left."""
    from torchbtf.data import dfmf

    path = tmp_path / "f.btf"
    save_dfmf(btf, path, components=6, dtype=torch.float32)
    monkeypatch.setattr(dfmf, "_MIN_SPLIT", 0)
    monkeypatch.setattr(dfmf, "_BLOCK", 16)
    monkeypatch.setattr(dfmf, "_workers", lambda: 2)
    src = DFMFSource(path)
    want = src.read(torch.tensor([0, 1]), torch.tensor([2, 3])).clone()
    parent_pool = dfmf._pool(2)
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child reports through its exit status
        ok = False
        signal.alarm(60)  # a hang (work queued to threads that are gone) ends the child, not the suite
        try:
            # The parent's pool may not run anything here (its idle count says threads that the
            # fork did not copy): the child gets its own.
            ok = torch.equal(src.read(torch.tensor([0, 1]), torch.tensor([2, 3])), want)
            ok = ok and dfmf._pool(2) is not parent_pool
        finally:
            os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_truncation_keeps_the_leading_components(btf, tmp_path):
    x = btf.to_tensor().reshape(12, -1)
    errs = []
    for k in (1, 3, 12):
        save_dfmf(btf, tmp_path / f"k{k}.btf", components=k, color_model="rgb", dtype=torch.float64)
        errs.append(float((load_dfmf(tmp_path / f"k{k}.btf").to_tensor().reshape(12, -1) - x).norm()))
        assert load_dfmf(tmp_path / f"k{k}.btf").meta["components"] == [k] * 3
    assert errs[0] > errs[1] > 1e3 * errs[2]
    # Eckart-Young: the rank-1 error per channel equals the tail of its singular values.
    s = torch.linalg.svdvals(btf.to_tensor().permute(2, 0, 1, 3, 4).reshape(3, 12, -1).double())
    assert errs[0] == pytest.approx(float(s[:, 1:].square().sum().sqrt()), rel=1e-6)


def test_cosine_flag_rotations_transposed_and_per_channel_components(btf, tmp_path):
    path = tmp_path / "c.btf"
    rot = torch.eye(3).expand(2, 3, 3) * torch.tensor([1.0, 2.0]).view(2, 1, 1)
    save_dfmf(btf, path, components=[12, 5, 2], color_model="ycocg", dtype=torch.float32, cosine=True,
              rotations=rot, channel_names=["Y", "Co", "Cg"])
    got = load_dfmf(path)
    assert got.meta["cosine"] and got.meta["components"] == [12, 5, 2]
    assert got.meta["channel_names"] == ["Y", "Co", "Cg"]
    torch.testing.assert_close(got.meta["rotations"], rot.double())
    # Y at full rank, chroma truncated: luminance (Y = (R + 2G + B) / 4) survives exactly.
    lum = torch.tensor([0.25, 0.5, 0.25]).view(1, 1, 3, 1, 1)
    torch.testing.assert_close((got.to_tensor() * lum).sum(2), (btf.to_tensor() * lum).sum(2), atol=2e-6, rtol=0)
    # The transposed arrangement (pixels in U) decodes to the same images.
    H, W = btf.shape[3:]
    src = DFMFSource(path)
    us = [torch.from_numpy(src.factors(c)[1].astype(np.float64)) for c in range(3)]
    ss = [torch.from_numpy(src.factors(c)[2].astype(np.float64)) for c in range(3)]
    write_dfmf(tmp_path / "t.btf", us, ss, btf.view_angles, btf.light_angles, H, W, color_model="ycocg",
               dtype=torch.float32, cosine=True, dirs_in_u=False)
    t = load_dfmf(tmp_path / "t.btf")
    assert not t.source.header.dirs_in_u
    torch.testing.assert_close(t.to_tensor(), got.to_tensor(), atol=0, rtol=0)


def test_lazy_decode_batches_subsets_and_consumers(btf, tmp_path):
    path = tmp_path / "b.btf"
    save_btf(btf, path, layout="dfmf")  # the defaults: 100 components (here: full rank), YUV, float16
    assert detect_layout(path) == "dfmf"
    lazy = load_btf(path)
    assert lazy.is_lazy and lazy.dtype == torch.float32 and lazy.encoding == "linear"
    full = lazy.to_tensor()
    v, l = torch.tensor([2, 0, 1, 2]), torch.tensor([3, 1, 1, 0])
    # Batches of other sizes: equal up to float32 round-off (BLAS sums in a size-dependent order).
    tol = 1e-6 * float(full.abs().max())
    torch.testing.assert_close(lazy.read_pairs(v, l), full[v, l], atol=tol, rtol=0)
    torch.testing.assert_close(lazy.view_stack(1), full[1], atol=tol, rtol=0)
    sub = lazy.subset(views=[2, 0], lights=[3])
    assert sub.is_lazy and sub.shape == (2, 1, 3, 8, 12)
    torch.testing.assert_close(sub.get(0, 0), full[2, 3], atol=tol, rtol=0)
    # A strided read decodes only the pixels kept, and they are the full decode's.
    for stride in (2, 5):
        part = lazy.read_stored(v, l, stride=stride)
        torch.testing.assert_close(part, full[v, l][..., ::stride, ::stride], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(sub.read_stored(torch.tensor([1]), torch.tensor([0]), stride=stride),
                                   full[0, 3][None, ..., ::stride, ::stride], atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="stride must be a positive int"):
        lazy.read_stored(v, l, stride=0)
    mem = load_btf(path, lazy=False)
    torch.testing.assert_close(mem.read_stored(v, l, stride=3), full[v, l][..., ::3, ::3], atol=0, rtol=0)
    assert not mem.is_lazy and torch.equal(mem.images, full)
    # Consumers see the same BTF whether it is lazy or in memory.
    from torchbtf.segment import segment

    a = segment(lazy, n_clusters=3, generator=torch.Generator().manual_seed(0))
    b = segment(mem, n_clusters=3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.labels, b.labels)


def test_open_reads_no_factor(btf, tmp_path):
    """Opening parses the header only: NaN factors are found by verify='full' alone."""
    path = tmp_path / "n.btf"
    save_dfmf(btf, path, components=4, dtype=torch.float32, color_model="rgb")
    src = DFMFSource(path)
    off = src.header.channels[1]["sxv"]
    del src
    raw = bytearray(path.read_bytes())
    raw[off:off + 4] = struct.pack("<f", float("nan"))
    path.write_bytes(bytes(raw))
    lazy = load_dfmf(path)
    assert lazy.source._cache == {}  # nothing converted or decoded yet
    with pytest.raises(DFMFError, match="channel 1: SxV contains NaN"):
        load_dfmf(path, verify="full")


def test_decode_on_the_btfs_device(btf, tmp_path):
    path = tmp_path / "d.btf"
    save_dfmf(btf, path, components=4)
    lazy = load_btf(path, device="cpu")
    assert lazy.get(0, 0).device.type == "cpu"
    if torch.cuda.is_available():  # pragma: no cover - CPU machines
        g = lazy.to("cuda")
        torch.testing.assert_close(g.get(1, 2).cpu(), lazy.get(1, 2), atol=1e-5, rtol=1e-5)
        assert ("cuda", "f") in {(k[0][:4], k[1]) for k in g.source._cache}


def test_fit_and_cli_on_a_btf_file(tmp_path, capsys):
    from torchbtf import BTFSAR
    from torchbtf.cli import main

    b, _ = synthetic_btf(sampling.ubo81()[::9], size=32, encoding="linear", seed=1)
    path = tmp_path / "material.btf"
    save_dfmf(b, path, components=40)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "9 views x 9 lights" in out and "yuv" in out and "[40, 40, 40]" in out
    model_path = tmp_path / "m.npz"
    assert main(["fit", str(path), "-o", str(model_path), "--clusters", "3", "--levels", "2", "--quiet"]) == 0
    m = BTFSAR.load(model_path)
    assert m.n_clusters == 3 and m.encoding == "linear" and m.fit_size == (32, 32)
    assert main(["info", str(tmp_path / "missing.btf")]) == 2
    assert "no such" in capsys.readouterr().err


# ----------------------------------------------------------------- errors
@pytest.fixture
def small(tmp_path):
    b, _ = synthetic_btf(views=DIRS[:2], lights=DIRS[:2], size=4, encoding="linear", seed=0)
    path = tmp_path / "s.btf"
    save_dfmf(b, path, components=4, dtype=torch.float16, version=4, xml="<x/>")
    return path


def _write(tmp_path, raw, name="x.btf"):
    p = tmp_path / name
    p.write_bytes(bytes(raw))
    return p


def test_truncated_files_are_refused_naming_what_is_missing(small, tmp_path):
    raw = small.read_bytes()
    h = read_dfmf_header(small)
    ends = {"signature": 5, "meta": 30, "sampling": 10 + struct.unpack_from("<I", raw, 10)[0] + 6,
            "factors": h.channels[2]["sxv"] + 3, "last byte": len(raw) - 1}
    for n in ends.values():
        with pytest.raises(DFMFError, match="truncated"):
            load_btf(_write(tmp_path, raw[:n]))
    with pytest.raises(DFMFError, match="the file is empty"):
        load_btf(_write(tmp_path, b""))
    with pytest.raises(DFMFError, match=r"channel 2 SXV \(64 values of 2 bytes\) needs 128 bytes"):
        load_btf(_write(tmp_path, raw[:len(raw) - 1]))


def test_unknown_signatures_versions_and_models(small, tmp_path):
    raw = bytearray(small.read_bytes())
    with pytest.raises(DFMFError, match="unknown signature"):
        load_btf(_write(tmp_path, b"!XYZ12345R" + raw[10:]))
    with pytest.raises(DFMFError, match="Bonn FMF file"):
        load_btf(_write(tmp_path, b"!FMF06FCR" + raw[9:]))
    bad = raw.copy()
    bad[14:18] = struct.pack("<I", 7)
    with pytest.raises(DFMFError, match=r"unknown meta-block version 7; supported: \[1, 2, 3, 4\]"):
        load_btf(_write(tmp_path, bad))
    h = read_dfmf_header(small)
    model_at = h.channels[0]["s"] - 1 - 12 - 48 - 4  # scalar size, sizes, mean + matrix, model
    for code, msg in ((2, "Lab"), (42, "unknown colour model 42")):
        bad = raw.copy()
        bad[model_at:model_at + 4] = struct.pack("<i", code)
        with pytest.raises(DFMFError, match=msg):
            load_btf(_write(tmp_path, bad))


def test_inconsistent_sizes(small, tmp_path):
    raw = bytearray(small.read_bytes())
    bad = raw.copy()
    bad[10:14] = struct.pack("<I", struct.unpack_from("<I", raw, 10)[0] + 4)
    with pytest.raises(DFMFError, match="inconsistent meta block"):
        load_btf(_write(tmp_path, bad))
    h = read_dfmf_header(small)
    rows_at = h.channels[1]["s"] - 8
    bad = raw.copy()
    bad[rows_at:rows_at + 4] = struct.pack("<I", 5)
    with pytest.raises(DFMFError, match=r"channel 1 stores a 5 x 16 matrix; the header has 2 x 2 = 4 directions"):
        load_btf(_write(tmp_path, bad))
    k_at = h.channels[0]["s"] - 12
    bad = raw.copy()
    bad[k_at:k_at + 4] = struct.pack("<I", 9)
    with pytest.raises(DFMFError, match=r"9 components, the header allows 1..4"):
        load_btf(_write(tmp_path, bad))
    bad = raw.copy()
    bad[h.channels[0]["s"] - 13] = 3
    with pytest.raises(DFMFError, match="unsupported scalar size 3"):
        load_btf(_write(tmp_path, bad))
    bad = raw.copy()
    at = raw.index(struct.pack("<II", 4, 4), h.channels[0]["s"] - 200)  # width, height
    bad[at:at + 4] = struct.pack("<I", 0)
    with pytest.raises(DFMFError, match="corrupt image size 0x4"):
        load_btf(_write(tmp_path, bad))


def test_per_view_light_lists(tmp_path):
    a = DIRS[:2]
    u, s = [torch.ones(4, 1)] * 3, [torch.ones(16, 1)] * 3
    moved = a + torch.tensor([[0.0, 0.0], [2.0, 0.0]], dtype=torch.float64)
    write_dfmf(tmp_path / "p.btf", u, s, a, a, 4, 4, light_angles_per_view=[a, moved])
    with pytest.raises(DFMFError, match=r"differ by up to 2 degrees \(> tol=0.6\)"):
        load_btf(tmp_path / "p.btf")
    assert load_btf(tmp_path / "p.btf", tol=3).meta["light_spread_deg"] == pytest.approx(2.0, abs=1e-4)
    write_dfmf(tmp_path / "q.btf", u, s, a, a, 4, 4, light_angles_per_view=[a, a[:1]])
    with pytest.raises(DFMFError, match="view 1 has 1 lights, view 0 has 2"):
        load_btf(tmp_path / "q.btf")
    bad_theta = torch.tensor([[0.0, 0.0], [200.0, 0.0]], dtype=torch.float64)
    write_dfmf(tmp_path / "r.btf", u, s, bad_theta, a, 4, 4)
    with pytest.raises(DFMFError, match=r"view directions: inclination outside \[0, pi\]"):
        load_btf(tmp_path / "r.btf")


def test_writer_and_loader_argument_errors(btf, tmp_path):
    with pytest.raises(ValueError, match="version must be one of"):
        save_dfmf(btf, tmp_path / "a.btf", version=5)
    with pytest.raises(ValueError, match="color_model must be one of"):
        save_dfmf(btf, tmp_path / "a.btf", color_model="lab")
    with pytest.raises(ValueError, match=r"channel 0: u must be \(4, K\)"):
        write_dfmf(tmp_path / "a.btf", [torch.ones(3, 1)] * 3, [torch.ones(16, 1)] * 3, DIRS[:2], DIRS[:2], 4, 4)
    with pytest.raises(ValueError, match="header version 3 stores 3 channels"):
        write_dfmf(tmp_path / "a.btf", [torch.ones(4, 1)], [torch.ones(16, 1)], DIRS[:2], DIRS[:2], 4, 4, version=3)
    assert not (tmp_path / "a.btf").exists()  # nothing half-written
    save_dfmf(btf, tmp_path / "ok.btf", components=2)
    with pytest.raises(ValueError, match="views/lights/sampling do not apply"):
        load_btf(tmp_path / "ok.btf", sampling=DIRS)
    with pytest.raises(FileNotFoundError):
        load_btf(tmp_path / "missing.btf")
    assert SIGNATURE == b"!DFMF08FCR"
