"""The notebook and its script twin: in sync, valid, and the twin runs at a small size."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"


def _make_notebook():
    spec = importlib.util.spec_from_file_location("make_notebook", NB_DIR / "make_notebook.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_notebook_matches_script_twin():
    import nbformat

    stored = nbformat.read(NB_DIR / "btfsar_tour.ipynb", as_version=4)
    nbformat.validate(stored)
    built = _make_notebook().build()
    assert [(c.cell_type, c.source) for c in stored.cells] == [(c.cell_type, c.source) for c in built.cells]
    kinds = [c.cell_type for c in stored.cells]
    assert kinds.count("code") >= 5 and kinds[0] == "markdown"


SMALL = {
    "TORCHBTF_NB_SIZE": "16",
    "TORCHBTF_NB_STEP": "8",
    "TORCHBTF_NB_CLUSTERS": "4",
    "TORCHBTF_NB_RENDER": "64",
}
OUTPUTS = ("clusters.png", "syntheses.png", "render.png", "render_depth.exr", "render_figure.png")


def _can_run_notebooks() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("nbclient", "ipykernel"))


@pytest.mark.render
def test_notebook_runs_small(tmp_path, monkeypatch):
    """Execute the notebook with nbclient (ipykernel installed), else its script twin, at CI size."""
    import torchbtf

    if not hasattr(torchbtf, "BTFSAR"):
        pytest.skip("torchbtf.BTFSAR is not available")
    for key, value in {**SMALL, "TORCHBTF_NB_OUT": str(tmp_path), "MPLBACKEND": "Agg"}.items():
        monkeypatch.setenv(key, value)
    t = time.perf_counter()
    if _can_run_notebooks():
        import nbclient
        import nbformat

        nb = nbformat.read(NB_DIR / "btfsar_tour.ipynb", as_version=4)
        client = nbclient.NotebookClient(
            nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
        )
        client.execute()
        stdout = "".join(
            o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
        )
    else:
        proc = subprocess.run(
            [sys.executable, str(NB_DIR / "btfsar_tour.py")],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        stdout = proc.stdout
    elapsed = time.perf_counter() - t
    assert elapsed < 60, f"the notebook took {elapsed:.1f} s at CI size"
    for name in OUTPUTS:
        assert (tmp_path / name).stat().st_size > 100, name
    assert "clusters computed" in stdout and "fitted 4 clusters" in stdout
