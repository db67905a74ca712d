"""Write ``btfsar_tour.ipynb`` from its script twin ``btfsar_tour.py`` (cells split at ``# %%``).

Run: ``python notebooks/make_notebook.py`` (the notebook test checks they are in sync).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "btfsar_tour.py"
NOTEBOOK = HERE / "btfsar_tour.ipynb"


def build(script: Path = SCRIPT) -> nbformat.NotebookNode:
    """The notebook of a ``# %%``-celled script (``# %% [markdown]`` cells are comments)."""
    cells, kind, lines = [], None, []

    def flush() -> None:
        text = "\n".join(lines).strip("\n")
        if kind == "markdown":
            md = "\n".join(
                line[2:] if line.startswith("# ") else line.lstrip("#") for line in text.splitlines()
            )
            cells.append(nbformat.v4.new_markdown_cell(md))
        elif kind == "code" and text:
            cells.append(nbformat.v4.new_code_cell(text))

    for line in script.read_text().splitlines():
        if line.startswith("# %%"):
            flush()
            kind, lines = ("markdown" if "[markdown]" in line else "code"), []
        else:
            lines.append(line)
    flush()
    for i, cell in enumerate(cells):
        cell.id = f"cell-{i:02d}"  # stable ids: regenerating gives the same file
    nb = nbformat.v4.new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.validate(nb)
    return nb


def main(out: Path = NOTEBOOK) -> None:
    nb = build()
    fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".ipynb.tmp")
    os.close(fd)
    nbformat.write(nb, tmp)
    os.replace(tmp, out)  # atomic


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else NOTEBOOK)
