"""Factor models on crops that benchmarks/real_textures.py does not use: a held-out yardstick.

14 crops of scikit-image's images (other regions and sizes of the benchmark's 8 sources, and
6 other images: camera's grass, astronaut's suit, page's text, retina, cell, microaneurysms),
non-square and of several sizes (64-128 px), each native and in the three band-limited
versions of :mod:`torchbtf.textures` (bicubic 2x upsampling, Gaussian blur 1.5 px, JPEG 60).
Per case and model (the defaults of benchmarks/real_textures.py: SAR, ms3, CAR, GMRF, with
stabilize=True, 4 seeds): the radial spectrum distance to the exemplar [dB] (mean of the
seeds), the worst plane's std ratio (mean of the seeds; ``!`` outside 0.9-1.1), the fit time;
beside them the Gaussian limit (random-phase synthesis from the exemplar's periodogram). Then
per model and version the median distance and the cases outside 0.9-1.1.

    python benchmarks/real_textures_heldout.py [--crops brick_b,cell] [--models sar,gmrf]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import table
from real_textures import Model, _metrics, _stds, random_phase, worst

from torchbtf.textures import DEGRADATIONS, _degrade

# name -> (skimage.data loader, top row, left column, height, width)
CROPS = {
    "brick_b": ("brick", 50, 300, 80, 120),
    "grass_b": ("grass", 350, 100, 112, 112),
    "gravel_b": ("gravel", 200, 380, 100, 90),
    "moon_b": ("moon", 350, 50, 96, 128),
    "ihc_b": ("immunohistochemistry", 300, 300, 96, 96),
    "hubble_b": ("hubble_deep_field", 100, 100, 96, 96),
    "chelsea_cheek": ("chelsea", 200, 40, 72, 90),
    "coffee_left": ("coffee", 150, 10, 96, 64),
    "camera_grass": ("camera", 330, 380, 90, 110),
    "astro_suit": ("astronaut", 400, 30, 80, 80),
    "page_text": ("page", 30, 40, 96, 128),
    "retina": ("retina", 600, 300, 112, 112),
    "cell": ("cell", 200, 200, 96, 96),
    "microan": ("microaneurysms", 10, 10, 80, 80),
}
MARGIN = 8  # source pixels around a crop that the degradations see (clipped at the image border)


def _source(loader: str) -> np.ndarray:
    import skimage.data

    img = getattr(skimage.data, loader)()
    return img[..., None] if img.ndim == 2 else img[..., :3]


def crop(name: str, deg: str) -> torch.Tensor:
    """The held-out crop ``name`` in version ``deg``, ``(1, C, h, w)`` float32 in [0, 1] (8-bit)."""
    loader, r, c, h, w = CROPS[name]
    s, m = _source(loader), MARGIN
    if deg == "upsample2":  # a half-size patch enlarged 2x, its margin cut off
        p = s[r - m // 2:r + h // 2 + m // 2, c - m // 2:c + w // 2 + m // 2]
        out = _degrade(p, deg)[m:m + h, m:m + w]
    else:
        r0, c0 = max(r - m, 0), max(c - m, 0)
        out = _degrade(s[r0:r + h + m, c0:c + w + m], deg)[r - r0:r - r0 + h, c - c0:c - c0 + w]
    if out.shape[:2] != (h, w):
        raise ValueError(f"crop {name!r} does not fit its source")
    return torch.from_numpy(np.ascontiguousarray(out.transpose(2, 0, 1)))[None].float() / 255


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", default=",".join(CROPS))
    ap.add_argument("--models", default="sar,ms3,car,gmrf")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    names, models = a.crops.split(","), a.models.split(",")
    degs = DEGRADATIONS
    rows = []
    for n in names:
        for deg in degs:
            x = crop(n, deg); sx = _stds(x)
            gs = [random_phase(x, torch.Generator().manual_seed(100+s)) for s in range(4)]
            g = statistics.fmean(_metrics(y, x)["spectrum_db"] for y in gs)
            line = f"{n:14s} {deg:9s} gauss {g:5.2f}"
            for mn in models:
                M = Model(mn)
                try:
                    t = time.perf_counter(); p = M.fit(x); t = time.perf_counter() - t
                    ys = [M.sample(p, x.shape[-2:], torch.Generator().manual_seed(s)) for s in range(4)]
                    fin = all(bool(torch.isfinite(y).all()) for y in ys)
                    wr = worst((torch.stack([_stds(y) for y in ys]).mean(0) / sx).tolist())
                    spec = statistics.fmean(_metrics(y, x)["spectrum_db"] for y in ys)
                    flag = "!" if (wr < 0.9 or wr > 1.1 or not fin) else " "
                    line += f" | {mn} {spec:5.2f} {wr:4.2f}{flag} {1e3*t:5.0f}ms"
                    rows.append((n, deg, mn, spec, wr, fin))
                except (ValueError, RuntimeError) as e:  # an unstable fit is a result too
                    line += f" | {mn} ERR {type(e).__name__}: {str(e)[:60]}"
                    rows.append((n, deg, mn, float('nan'), float('nan'), False))
            print(line, flush=True)
    summary = []
    for mn in models:
        for deg in degs:
            sel = [r for r in rows if r[2] == mn and r[1] == deg]
            bad = sum(not (0.9 <= r[4] <= 1.1 and r[5]) for r in sel)
            summary.append([mn, deg, f"{statistics.median(r[3] for r in sel):.2f}", f"{bad}/{len(sel)}"])
    print()
    print(table(summary, ["model", "version", "median spec [dB]", "cases outside 0.9–1.1 (or failed)"]))

if __name__ == "__main__":
    main()
