import os

import numpy as np
import pytest
import torch

from torchbtf import io


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_exr_round_trip_exact(tmp_path, dtype):
    x = (torch.rand(3, 9, 11) * 10 - 2).to(dtype)
    p = tmp_path / "rgb.exr"
    io.write_exr(p, x)
    y = io.read_exr(p)
    assert y.dtype == dtype and torch.equal(y, x)
    assert io.exr_channel_names(p) == ["R", "G", "B"]


def test_exr_channel_sets(tmp_path):
    z = torch.rand(5, 6)
    io.write_exr(tmp_path / "z.exr", z, channels=["Z"])
    assert torch.equal(io.read_exr(tmp_path / "z.exr"), z[None])
    n = torch.randn(3, 5, 6)
    io.write_exr(tmp_path / "n.exr", n, channels=["X", "Y", "Z"])
    assert io.exr_channel_names(tmp_path / "n.exr") == ["X", "Y", "Z"]
    assert torch.equal(io.read_exr(tmp_path / "n.exr"), n)
    mixed = {"R": torch.rand(5, 6), "G": torch.rand(5, 6), "B": torch.rand(5, 6),
             "Z": torch.rand(5, 6).half(), "depth.conf": torch.rand(5, 6)}
    io.write_exr(tmp_path / "m.exr", mixed)
    assert io.exr_channel_names(tmp_path / "m.exr") == ["R", "G", "B", "Z", "depth.conf"]
    got = io.read_exr_channels(tmp_path / "m.exr")
    assert got["Z"].dtype == torch.float16 and torch.equal(got["Z"], mixed["Z"])
    sel = io.read_exr(tmp_path / "m.exr", channels=["Z", "R"])
    assert sel.dtype == torch.float32 and torch.equal(sel[1], mixed["R"])
    with pytest.raises(ValueError, match="no channel"):
        io.read_exr(tmp_path / "m.exr", channels=["Q"])


def test_exr_non_contiguous_and_float64(tmp_path):
    base = torch.rand(7, 5, 3)
    x = base.permute(2, 1, 0)  # strided view: OpenEXR would write garbage without a copy
    assert not x.is_contiguous()
    io.write_exr(tmp_path / "t.exr", x)
    assert torch.equal(io.read_exr(tmp_path / "t.exr"), x)
    d = torch.rand(2, 4, 4, dtype=torch.float64)
    io.write_exr(tmp_path / "d.exr", d.numpy(), channels=["U", "V"])
    y = io.read_exr(tmp_path / "d.exr")
    assert y.dtype == torch.float32 and torch.equal(y, d.float())
    io.write_exr(tmp_path / "h.exr", torch.rand(3, 4, 4), half=True)
    assert io.read_exr(tmp_path / "h.exr").dtype == torch.float16


def test_exr_atomic_and_errors(tmp_path):
    p = tmp_path / "a.exr"
    io.write_exr(p, torch.ones(3, 4, 4))
    before = p.read_bytes()
    with pytest.raises(ValueError, match="shape"):
        io.write_exr(p, {"R": torch.ones(4, 4), "G": torch.ones(3, 3)})
    with pytest.raises(TypeError, match="float16/float32"):
        io.write_exr(p, torch.ones(3, 4, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match="channel names"):
        io.write_exr(p, torch.ones(5, 4, 4))
    assert p.read_bytes() == before  # failed writes leave the old file alone
    assert sorted(os.listdir(tmp_path)) == ["a.exr"]  # and no temp files behind
    (tmp_path / "bad.exr").write_bytes(b"not an exr file at all" * 10)
    with pytest.raises(ValueError, match="cannot read EXR"):
        io.read_exr(tmp_path / "bad.exr")
    with pytest.raises(FileNotFoundError):
        io.read_exr(tmp_path / "missing.exr")


def test_png_jpeg(tmp_path):
    x = torch.randint(0, 256, (3, 10, 12), dtype=torch.uint8)
    io.write_image(tmp_path / "a.png", x)
    assert torch.equal(io.read_image(tmp_path / "a.png"), x)
    g = torch.randint(0, 65536, (1, 6, 6), dtype=torch.int32).to(torch.uint16)
    io.write_image(tmp_path / "g16.png", g)
    back = io.read_image(tmp_path / "g16.png", mode=None)
    assert back.dtype == torch.uint16 and torch.equal(back, g)
    smooth = torch.linspace(0, 255, 16 * 16).view(1, 16, 16).expand(3, 16, 16).round().to(torch.uint8)
    io.write_image(tmp_path / "a.jpg", smooth, quality=95)
    j = io.read_image(tmp_path / "a.jpg")
    assert j.shape == (3, 16, 16)
    assert float((j.float() - smooth.float()).abs().mean()) < 3.0
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="cannot read image"):
        io.read_image(tmp_path / "bad.png")
    with pytest.raises(ValueError, match="extension"):
        io.write_image(tmp_path / "a.xyz", x)
    assert not any(n.startswith(".") for n in os.listdir(tmp_path))


def test_atomic_open_cleans_up_on_error(tmp_path):
    p = tmp_path / "f.bin"
    with pytest.raises(RuntimeError), io.atomic_open(p) as f:
        f.write(b"partial")
        raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []
    np.testing.assert_equal(os.path.exists(p), False)


def test_atomic_writes_get_the_usual_file_mode(tmp_path):
    """mkstemp makes 0600 files; atomically written outputs get 0666 & ~umask like open() would."""
    import os
    import stat

    from torchbtf.io import atomic_open

    old = os.umask(0o022)
    try:
        with atomic_open(tmp_path / "x.bin") as f:
            f.write(b"abc")
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "x.bin").st_mode) == 0o644
