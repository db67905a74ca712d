"""Benchmark of the BTF data layer: synthetic rendering, writing and lazy reading.

Run: ``.venv/bin/python benchmarks/data.py`` (writes into ``bench_out/data``; prints one line
per measurement). Timings depend on the machine and its load.
"""

from __future__ import annotations

import os
import shutil
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from torchbtf.data import load_btf, sampling, save_btf, synthetic_btf


def timed(label: str, fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    dt = time.perf_counter() - t
    print(f"{label:<58s} {dt:8.2f} s")
    return out, dt


def main() -> None:
    out = os.path.join("bench_out", "data")
    shutil.rmtree(out, ignore_errors=True)
    os.makedirs(out, exist_ok=True)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")

    (btf, _truth), _ = timed("synthetic_btf ubo81 x ubo81, 64x64, sRGB", synthetic_btf, size=64, seed=0)
    timed("synthetic_btf ubo81 x ubo81, 64x64, linear float32", synthetic_btf, size=64, seed=0,
          encoding="linear")
    timed("synthetic_btf 10 x 10 directions, 256x256", synthetic_btf, sampling.ubo81()[::8], size=256)
    print(f"{'in-memory uint8 bytes (81x81x3x64x64)':<58s} {btf.nbytes_stored:>10d}")

    zpath = os.path.join(out, "synthetic_ubo2003.zip")
    timed("save_btf 6561 JPEGs (64x64) into a UBO2003 zip", save_btf, btf, zpath)
    lazy, _ = timed("load_btf zip (lazy, header check of 6561 images)", load_btf, zpath)
    print(f"{'bytes stored in zip':<58s} {lazy.nbytes_stored:>10d}")

    def iterate():
        n = 0
        for _, _, x in lazy.batches(512):
            n += x.shape[0]
        return n

    n, dt = timed("iterate all 6561 images lazily (decode JPEG, float32)", iterate)
    print(f"{'images per second (lazy zip)':<58s} {n / dt:10.0f}")
    timed("view_stack (81 lights of one view, lazy)", lazy.view_stack, 40)
    v, l = lazy.nearest(44.0, 10.0, 31.0, 200.0)
    timed("image() of the nearest measured pair (lazy)", lazy.image, 44.0, 10.0, 31.0, 200.0)
    print(f"nearest(44, 10, 31, 200) -> view {v} {lazy.view_angles[v].tolist()}, "
          f"light {l} {lazy.light_angles[l].tolist()}")


if __name__ == "__main__":
    main()
