"""The user-facing scripts under scripts/."""
import importlib.util
from pathlib import Path

import pytest
import torch

from torchbtf import BTFSAR
from torchbtf.data import sampling, synthetic_btf
from torchbtf.io import read_image

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    btf, _ = synthetic_btf(sampling=sampling.hemisphere([0, 45], [1, 4]), size=32, seed=0)
    path = tmp_path_factory.mktemp("m") / "m.npz"
    BTFSAR(n_clusters=3, levels=2, periodic=True, progress=False).fit(btf).save(path)
    return path


def test_generate_dataset_is_reproducible_and_resumable(model_file, tmp_path):
    gen = _load("generate_dataset")
    assert gen.main([str(model_file), "-o", str(tmp_path / "a"), "-n", "4", "--size", "24"]) == 0
    assert gen.main([str(model_file), "-o", str(tmp_path / "b"), "-n", "2", "--start", "2", "--size", "24"]) == 0
    for i in (2, 3):  # the resumed run writes the very same samples
        assert torch.equal(read_image(tmp_path / "a" / f"{i:06d}.png"), read_image(tmp_path / "b" / f"{i:06d}.png"))
    rows = (tmp_path / "a" / "index_000000.csv").read_text().splitlines()
    assert rows[0].startswith("index,model,cluster") and len(rows) == 5
    assert read_image(tmp_path / "a" / "000000.png").shape == (3, 24, 24)
