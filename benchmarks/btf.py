"""BTF-SAR end to end: the UBO2003 shape (81 × 81 directions, 256² × 3).

Full fit (time, peak memory), synthesis of one 1024² query (cold and warm filter cache),
compression ratio from the saved file, and fidelity against the number of clusters and levels.

    python benchmarks/btf.py [--size 256] [--threads 1] [--sweep-size 64]
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, median_time, table

from torchbtf import BTFSAR
from torchbtf.data import sampling, synthetic_btf
from torchbtf.metrics import fidelity_report

TARGETS = {"fit_s": 60.0, "peak_gb": 4.0, "synth_s": 0.3, "ratio": 5000.0}


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # KiB on Linux


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sweep-size", type=int, default=64)
    ap.add_argument("--no-sweep", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# BTF-SAR benchmark ({machine()})\n")

    t = time.perf_counter()
    btf, _ = synthetic_btf(sampling=sampling.ubo81(), size=args.size, seed=0)
    t_render = time.perf_counter() - t
    rss_btf = peak_rss_gb()
    model = BTFSAR(n_clusters=20, levels=3, periodic=True, progress=False)
    t = time.perf_counter()
    model.fit(btf, generator=torch.Generator().manual_seed(0))
    t_fit = time.perf_counter() - t
    rss_fit = peak_rss_gb()
    with tempfile.TemporaryDirectory() as d:
        path = model.save(Path(d) / "material.npz")
        nbytes = path.stat().st_size
        ratio = model.compression_ratio(btf, path)
    g = torch.Generator().manual_seed(0)
    queries = [(45.0, 90.0, 0.0, 0.0), (60.0, 180.0, 30.0, 90.0), (15.0, 0.0, 75.0, 270.0)]
    cold = []
    for q in queries:
        k = int(model.cluster_of(*q)[0])
        for m in model._model().models:
            if hasattr(m.synthesizer, "clear_cache"):
                m.synthesizer.clear_cache()
        t = time.perf_counter()
        model.synthesize_cluster(k, (1024, 1024), g)
        cold.append(time.perf_counter() - t)
    warm = median_time(lambda: model.synthesize(*queries[0], size=(1024, 1024), generator=g), repeats=5)
    cold_med = sorted(cold)[len(cold) // 2]
    rows = [
        [f"render synthetic BTF 81×81×{args.size}²×3", f"{t_render:.1f} s", "–", "–"],
        ["fit (n_clusters=20, levels=3, SAR LS)", f"{t_fit:.1f} s", f"≤ {TARGETS['fit_s']:.0f} s",
         "yes" if t_fit <= TARGETS["fit_s"] else "no"],
        ["  of which range map / segmentation / factor models",
         " / ".join(f"{v:.2f}" for v in model.fit_info["times"].values()) + " s", "–", "–"],
        ["peak RSS after rendering the BTF", f"{rss_btf:.2f} GB", "–", "–"],
        ["peak RSS after the fit (whole process, BTF included)", f"{rss_fit:.2f} GB", f"≤ {TARGETS['peak_gb']:.0f} GB",
         "yes" if rss_fit <= TARGETS["peak_gb"] else "no"],
        ["synthesis 1024²×3, one query, warm filter cache (median)", f"{warm * 1e3:.0f} ms", f"≤ {TARGETS['synth_s'] * 1e3:.0f} ms",
         "yes" if warm <= TARGETS["synth_s"] else "no"],
        ["synthesis 1024²×3, one query, cold (filters built; median of 3)", f"{cold_med * 1e3:.0f} ms", "–", "–"],
        ["model file", f"{nbytes} bytes", "–", "–"],
        ["compression ratio (BTF as stored / model file)", f"{ratio:.0f}:1", f"≥ {TARGETS['ratio']:.0f}:1",
         "yes" if ratio >= TARGETS["ratio"] else "no"],
    ]
    print(table(rows, ["step", "measured", "target", "met"]))
    print(f"\nBTF as stored: {btf.nbytes_stored} bytes (uint8 sRGB in memory)")

    if args.no_sweep:
        return 0
    print(f"\n## Fidelity against clusters and levels (synthetic BTF 81×81×{args.sweep_size}², 16 fixed pairs)\n")
    small, _ = synthetic_btf(sampling=sampling.ubo81(), size=args.sweep_size, seed=1)
    pairs = torch.stack([torch.randint(0, 81, (16,), generator=torch.Generator().manual_seed(7)),
                         torch.randint(0, 81, (16,), generator=torch.Generator().manual_seed(8))], 1)
    sweep = []
    for n_clusters in (5, 10, 20, 40):
        for levels in (1, 2, 3):
            m = BTFSAR(n_clusters=n_clusters, levels=levels, periodic=True, progress=False)
            t = time.perf_counter()
            m.fit(small, generator=torch.Generator().manual_seed(0))
            tf = time.perf_counter() - t
            rep = fidelity_report(m, small, pairs=pairs, generator=torch.Generator().manual_seed(0))
            med = rep.median
            sweep.append([n_clusters, levels, f"{tf:.1f}", *(f"{float(v):.3f}" for v in med.values())])
            header_tail = list(med.keys())
    print(table(sweep, ["clusters", "levels", "fit [s]", *header_tail]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
