import pytest
import torch

from torchbtf import BTFSAR
from torchbtf.cli import main
from torchbtf.io import read_exr, read_image


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "m.npz"
    assert main(["fit", "synthetic:32", "-o", str(path), "--clusters", "4", "--levels", "2", "--periodic", "--quiet"]) == 0
    return path


def test_fit_info_synthesize_png_and_exr(model_path, tmp_path, capsys):
    m = BTFSAR.load(model_path)
    assert m.n_clusters == 4 and m.levels == 2
    assert main(["info", str(model_path)]) == 0
    out = capsys.readouterr().out
    assert "81 views x 81 lights" in out and "level 1" in out
    png = tmp_path / "a.png"
    assert main(["synthesize", str(model_path), "--angles", "45", "0", "0", "0", "--size", "40", "56", "-o", str(png)]) == 0
    img = read_image(png)
    assert img.shape == (3, 40, 56) and img.dtype == torch.uint8 and img.float().std() > 1
    exr = tmp_path / "a.exr"
    assert main(["synthesize", str(model_path), "--angles", "45", "0", "0", "0", "--size", "40", "56", "-o", str(exr),
                 "--shading", "bump", "--interpolation", "blend"]) == 0
    lin = read_exr(exr)
    assert lin.shape == (3, 40, 56) and torch.isfinite(lin).all() and float(lin.min()) >= 0


def test_errors_exit_2_with_a_message(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing.npz")]) == 2
    assert "error: no model file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    assert main(["synthesize", str(bad), "--angles", "0", "0", "0", "0", "-o", str(tmp_path / "x.png")]) == 2
    assert "not a readable torchbtf model" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
    with pytest.raises(SystemExit):
        main(["synthesize"])  # argparse: missing arguments


def test_demo_quick_writes_images_and_report(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--quick"]) == 0
    report = (out / "report.txt").read_text()
    assert "SAR on a real texture" in report and "compression" in report and "median" in report
    assert read_image(out / "wood_sar_256.png").shape == (3, 256, 256)
    assert read_image(out / "btf_syntheses.png").shape == (3, 512, 1024)
    assert BTFSAR.load(out / "material.npz").n_clusters == 6


def test_linear_textures_are_srgb_encoded_in_8_bit_files(tmp_path):
    from torchbtf.cli import save_texture
    from torchbtf.data import linear_to_srgb

    lin = torch.full((3, 4, 4), 0.2)
    save_texture(tmp_path / "lin.png", lin, encoding="linear")
    expect = int(float(linear_to_srgb(torch.tensor(0.2))) * 255 + 0.5)
    assert int(read_image(tmp_path / "lin.png")[0, 0, 0]) == expect
    save_texture(tmp_path / "srgb.png", lin, encoding="srgb")
    assert int(read_image(tmp_path / "srgb.png")[0, 0, 0]) == int(0.2 * 255 + 0.5)
