"""Benchmark of the UBO2014 (DFMF ``.btf``) reader: open time, decode rate, BTFSAR fit memory.

Builds synthetic DFMF files of UBO2014's shape: 151 x 151 directions (``sampling.ubo151``),
3 channels (YUV), 100 float16 components per channel, at 400x400 (and 256x256 for the decode
rate). Their content is a synthetic BTF rendered at 48x48 for every direction pair, factored
by an SVD and its eigen-textures upsampled bilinearly: the decoded images are smooth, real-
looking BTF images (what matters for the fit), and the factors have UBO2014's sizes (what
matters for the timings).

Run: ``.venv/bin/python benchmarks/dfmf.py [--threads 1 2] [--skip-fit] [--decode-only] [--out bench_out/dfmf]``.
Prints markdown tables. Every rate is printed beside the floor measured in the same run: the
bare float32 matrix products of the same sizes, in numpy's OpenBLAS and in torch's MKL, with
the same thread count (what decoding cannot beat), and the load average of the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from threadpoolctl import threadpool_limits

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks._util import machine, median_time, table
from torchbtf.data import load_btf, sampling, synthetic_btf
from torchbtf.data.dfmf import _YUV2RGB, write_dfmf

K = 100


def factors(size: int, base: int = 48, seed: int = 0) -> tuple[list, list, torch.Tensor]:
    """YUV factors (U (22801, K), SxV (size^2, K)) of a synthetic 151 x 151 BTF, upsampled."""
    dirs = sampling.ubo151()
    btf, _ = synthetic_btf(views=dirs, lights=dirs, size=base, encoding="linear", seed=seed)
    V, L, C, H, W = btf.shape
    rgb2yuv = torch.linalg.inv(torch.tensor(_YUV2RGB, dtype=torch.float64)).float()
    d = (rgb2yuv @ btf.to_tensor().permute(2, 0, 1, 3, 4).reshape(C, -1)).view(C, V * L, H * W)
    del btf
    us, sxvs = [], []
    for c in range(C):
        u, s, v = torch.svd_lowrank(d[c], q=K + 10, niter=2)
        img = (v[:, :K] * s[:K]).T.reshape(K, 1, H, W)  # eigen-textures
        up = F.interpolate(img, size=(size, size), mode="bilinear", align_corners=False)
        us.append(u[:, :K].contiguous())
        sxvs.append(up.reshape(K, -1).T.contiguous())
    return us, sxvs, dirs


def build(path: str, size: int, fac: tuple) -> float:
    us, sxvs, dirs = fac
    if size * size != sxvs[0].shape[0]:
        raise ValueError("factor size mismatch")
    t = time.perf_counter()
    write_dfmf(path, us, sxvs, dirs, dirs, size, size, color_model="yuv", dtype=torch.float16, version=4)
    return time.perf_counter() - t


def open_time(path: str) -> tuple[float, float]:
    """(median in-process load_btf, load_btf in a fresh interpreter) seconds."""
    warm = median_time(lambda: load_btf(path), repeats=5)
    code = (f"import time, sys; sys.path.insert(0, {os.getcwd()!r}); from torchbtf.data import load_btf; "
            f"t = time.perf_counter(); b = load_btf({path!r}); print(time.perf_counter() - t)")
    fresh = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    return warm, fresh


def decode_rates(path: str, batches: list[int], threads: list[int], repeats: int = 7) -> list[list]:
    """Decoded images/s of random pairs beside the bare products, timed alternately (load drifts).

    Per (threads, batch): the decoder (numpy's OpenBLAS, the default on the CPU), the torch.mm
    decoder it replaced (``cpu_backend="torch"``), and the floor: the same three products
    ``(N, K) @ (K, H*W)`` into a preallocated output, in OpenBLAS and in torch (MKL), with the
    same thread count; the better of the two is the floor the ratio is taken against.
    """
    btf = load_btf(path)
    g = torch.Generator().manual_seed(0)
    rows = []
    for nt in threads:
        torch.set_num_threads(nt)
        for n in batches:
            rows.append(_rate_row(btf, nt, n, g, repeats))
    btf.source.cpu_backend = "openblas"
    return rows


def _rate_row(btf, nt: int, n: int, g: torch.Generator, repeats: int) -> list:
    V, L = btf.shape[:2]
    src = btf.source
    k = torch.randint(0, V * L, (n,), generator=g)
    v, l = k // L, k % L
    for backend in ("torch", "openblas"):  # first use converts the factors (timed apart)
        src.cpu_backend = backend
        btf.read_pairs(v[:2], l[:2])
    f = src._cpu_factors(1)
    a = [d[k.numpy()] for d in f["dirs"]]
    pix = [np.ascontiguousarray(np.concatenate(b, axis=1)) for b in f["blocks"]]
    out = np.empty((n, pix[0].shape[1]), np.float32)
    ta, tp, to = [torch.from_numpy(x) for x in a], [torch.from_numpy(x) for x in pix], torch.from_numpy(out)
    flops = 2 * n * sum(p.shape[0] * p.shape[1] for p in pix)

    def floor_np() -> None:
        with threadpool_limits(nt, user_api="blas"):
            for x, p in zip(a, pix):
                np.matmul(x, p, out=out)

    def floor_torch() -> None:
        for x, p in zip(ta, tp):
            torch.mm(x, p, out=to)

    def decode(backend: str) -> None:
        src.cpu_backend = backend
        btf.read_pairs(v, l)

    runs = {"ob": lambda: decode("openblas"), "mm": lambda: decode("torch"), "fnp": floor_np, "fmm": floor_torch}
    t: dict[str, list[float]] = {key: [] for key in runs}
    cpu: list[float] = []
    for _ in range(repeats + 1):
        for key, fn in runs.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            t[key].append(time.perf_counter() - t0)
            if key == "ob":
                cpu.append(time.process_time() - c0)
    m = {key: statistics.median(x[1:]) for key, x in t.items()}
    best = min(m["fnp"], m["fmm"])
    return [nt, n, f"{n / m['ob']:.0f}", f"{n / statistics.median(cpu[1:]):.0f}", f"{flops / m['ob'] / 1e9:.1f}",
            f"{n / m['mm']:.0f}",
            f"{n / m['fnp']:.0f} ({flops / m['fnp'] / 1e9:.1f})", f"{n / m['fmm']:.0f} ({flops / m['fmm'] / 1e9:.1f})",
            f"{best / m['ob']:.2f}"]


DECODE_COLUMNS = ["threads", "batch", "decoded images/s", "decoded images per CPU-second", "decode GFLOP/s",
                  "before: torch.mm decode images/s", "floor: OpenBLAS products images/s (GFLOP/s)",
                  "floor: torch.mm products images/s (GFLOP/s)", "decode / best floor"]


def fit_memory(path: str, clusters: int, levels: int) -> dict:
    """BTFSAR fit in a fresh process: wall time and peak resident memory (ru_maxrss)."""
    code = f"""
import json, resource, sys, time, torch
sys.path.insert(0, {os.getcwd()!r})
torch.set_num_threads({torch.get_num_threads()})
from torchbtf import BTFSAR
from torchbtf.data import load_btf
t = time.perf_counter()
btf = load_btf({path!r})
m = BTFSAR(n_clusters={clusters}, levels={levels}, progress=False).fit(btf, generator=torch.Generator().manual_seed(0))
dt = time.perf_counter() - t
print(json.dumps({{"seconds": dt, "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "clusters": m.n_clusters, "times": m.fit_info["times"]}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def decode_table(path: str, size: int, threads: list[int]) -> None:
    print(f"\n### decode rate, {size}x{size} images (3 channels, {K} components each), CPU\n")
    load = os.getloadavg()[0]
    rate = decode_rates(path, [64, 256], threads)
    print(table(rate, DECODE_COLUMNS))
    print(f"\nload average (1 min) before / after: {load:.2f} / {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs "
          "(other processes share the cores: compare the ratios)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join("bench_out", "dfmf"))
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--skip-fit", action="store_true")
    ap.add_argument("--decode-only", action="store_true",
                    help="only the 256x256 file (its factors from a 256x256 upsampling) and its decode rates")
    ap.add_argument("--clusters", type=int, default=20)
    ap.add_argument("--levels", type=int, default=3)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    torch.set_num_threads(a.threads[0])
    print(f"machine: {machine()}")
    if a.decode_only:
        p256 = os.path.join(a.out, "ubo2014_256.btf")
        build(p256, 256, factors(256))
        decode_table(p256, 256, a.threads)
        return
    t = time.perf_counter()
    us, sxvs, dirs = factors(400)
    print(f"factors of a synthetic 151x151 BTF (48x48 rendered, SVD, upsampled): {time.perf_counter() - t:.1f} s")
    p400 = os.path.join(a.out, "ubo2014_400.btf")
    t_write = build(p400, 400, (us, sxvs, dirs))
    # The 256x256 file: the same eigen-textures resampled to 256x256.
    img = torch.stack([s.T.reshape(K, 400, 400) for s in sxvs])
    s256 = [F.interpolate(x[:, None], size=(256, 256), mode="bilinear", align_corners=False).reshape(K, -1).T
            for x in img]
    del img
    p256 = os.path.join(a.out, "ubo2014_256.btf")
    build(p256, 256, (us, [x.contiguous() for x in s256], dirs))
    del us, sxvs, s256

    rows = []
    for p, size in ((p400, 400), (p256, 256)):
        warm, fresh = open_time(p)
        rows.append([f"151x151 dirs, {size}x{size}, 3x{K} f16", f"{os.path.getsize(p) / 2**20:.0f}",
                     f"{warm * 1e3:.1f}", f"{fresh * 1e3:.1f}"])
    print(f"\nwrite {p400}: {t_write:.1f} s\n")
    print(table(rows, ["synthetic DFMF", "file MiB", "load_btf ms (median of 5)", "load_btf ms (fresh process)"]))

    for p, size in ((p256, 256), (p400, 400)):
        decode_table(p, size, a.threads)
    torch.set_num_threads(a.threads[0])

    if not a.skip_fit:
        r = fit_memory(p400, a.clusters, a.levels)
        print(f"\n### BTFSAR fit on the 400x400 file ({a.clusters} clusters, {a.levels} levels, "
              f"{torch.get_num_threads()} thread(s))\n")
        print(table([[f"{r['seconds']:.0f}", f"{r['maxrss_kb'] / 2**20:.2f}",
                      ", ".join(f"{k} {v:.0f} s" for k, v in r["times"].items())]],
                    ["fit s", "peak RSS GiB (ru_maxrss)", "stages"]))


if __name__ == "__main__":
    main()
