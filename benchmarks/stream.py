"""TextureStream throughput: samples/s of 256²×3 float32 with cached filters, one thread.

Each model is fitted on scikit-image's wood texture (64², "3 neighbours"); the params batch
holds ``--entries`` fits (crops of the texture) so the stream picks among several filters, as
it would among the clusters of a BTF model. The first pass over the entries (filter builds) is
excluded: the timed part is the steady state the issue's target refers to
(≥ 500 samples/s per core for SAR). The baseline is the irreducible work of an FFT synthesis:
drawing the noise plus ``rfft2`` + ``irfft2`` of the same planes.

    python benchmarks/stream.py [--threads 1] [--samples 400] [--size 256] [--entries 4]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, table

from torchbtf import Support
from torchbtf.data.stream import TextureStream
from torchbtf.models.car import CAREstimator
from torchbtf.models.gmrf import GMRFEstimator
from torchbtf.models.sar import SAREstimator
from torchbtf.textures import builtin_texture

TARGET = {"sar": 500.0}


def fitted(entries: int) -> dict[str, object]:
    wood = builtin_texture(size=96)
    crops = torch.cat([wood[..., 8 * k:8 * k + 64, 4 * k:4 * k + 64] for k in range(entries)])
    return {
        "sar": SAREstimator(Support.nearest(3, planes=3), stabilize=True)(crops),
        "sar-pca2d": SAREstimator(Support.nearest(3, planes=3), spectral="pca2d", stabilize=True)(crops),
        "car": CAREstimator(stabilize=True)(crops),
        "gmrf": GMRFEstimator(stabilize=True)(crops),
    }


def rate(fn, n: int) -> tuple[float, float]:
    """Calls per second of ``fn(i)`` over ``n`` calls: per wall second and per CPU second of
    this process (the CPU rate is the fairer number on a shared, oversubscribed machine)."""
    t, c = time.perf_counter(), time.process_time()
    for i in range(n):
        fn(i)
    return n / (time.perf_counter() - t), n / (time.process_time() - c)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--entries", type=int, default=4)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    size = (args.size, args.size)
    print(f"# TextureStream throughput ({machine()}; shared machine: numbers are noisy)\n")
    g = torch.Generator().manual_seed(0)

    def baseline():
        e = torch.randn(1, 3, *size, generator=g)
        return torch.fft.irfft2(torch.fft.rfft2(e), s=size)

    baseline()
    base, base_cpu = rate(lambda i: baseline(), args.samples)
    rows = [["noise + rfft2 + irfft2 (baseline)", f"{base:.0f}", f"{base_cpu:.0f}", "-", "-"]]
    for name, params in fitted(args.entries).items():
        ds = TextureStream(params, size=size, base_seed=0)
        for i in range(8 * args.entries):  # warm the filter cache (every entry drawn)
            ds.sample(i)
        n = args.samples if name != "car" else max(20, args.samples // 20)  # the recursion is slower
        r, r_cpu = rate(lambda i, ds=ds: ds.sample(10_000 + i), n)
        target = TARGET.get(name)
        rows.append([f"{name} ({args.entries} entries)", f"{r:.0f}", f"{r_cpu:.0f}", f"{r_cpu / base_cpu:.2f}",
                     "-" if target is None else f"{'met' if r_cpu >= target else 'MISSED'} (≥ {target:.0f}/CPU-s)"])
    print(table(rows, ["source", f"samples/s ({args.size}²×3 f32)", "per CPU-s", "÷ baseline (CPU)", "target"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
