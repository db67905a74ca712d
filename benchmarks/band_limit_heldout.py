"""Held-out check of the band-limit factor: synthesis against the *other* crop of each material.

Fits each factor model (:func:`torchbtf.factor_model` defaults, ``stabilize=True``: SAR, CAR,
GMRF) with and without ``band_limit`` on crop 0 of the 8 textures × 4 versions of
``benchmarks/real_textures.py`` (96²) and measures the spectrum distance of 4 syntheses to crop 1
(a disjoint crop that the fit never saw), beside the floor (crop 0 against crop 1). Prints a
markdown table of medians over textures.

    OMP_NUM_THREADS=1 python benchmarks/band_limit_heldout.py [--models sar,car,gmrf]
"""
import argparse
import statistics

import torch

import torchbtf
from torchbtf import metrics
from torchbtf.textures import DEGRADATIONS, REAL_TEXTURES, real_texture

MODELS = ("sar", "car", "gmrf")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(MODELS), help=f"comma list from {MODELS}")
    a = ap.parse_args(argv)
    models = [m for m in a.models.split(",") if m]
    if bad := [m for m in models if m not in MODELS]:
        ap.error(f"unknown models {bad}; choose from {MODELS}")
    torch.set_num_threads(1)
    head = " | ".join(f"{m} off | {m} on" for m in models)
    print(f"| version | {head} | floor (crop 0 vs crop 1) |")
    print("|---|" + "---|" * (2 * len(models) + 1))
    for d in DEGRADATIONS:
        res = {(m, bl): [] for m in models for bl in (False, True)}
        fl = []
        for n in REAL_TEXTURES:
            x = real_texture(n, d, 96, crop=0, dtype=torch.float32)
            o = real_texture(n, d, 96, crop=1, dtype=torch.float32)
            fl.append(float(metrics.power_spectrum_distance(x, o)))
            for m in models:
                for bl in (False, True):
                    fm = torchbtf.factor_model(m, stabilize=True, band_limit=bl)
                    p = fm.fit(x)
                    res[m, bl].append(statistics.fmean(
                        float(metrics.power_spectrum_distance(
                            fm.sample(p, (96, 96), generator=torch.Generator().manual_seed(s)).clamp(0, 1), o))
                        for s in range(4)))
        cells = " | ".join(f"{statistics.median(res[m, False]):.2f} | {statistics.median(res[m, True]):.2f}"
                           for m in models)
        print(f"| {d} | {cells} | {statistics.median(fl):.2f} |", flush=True)


if __name__ == "__main__":
    main()
