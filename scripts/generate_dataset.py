"""Write a reproducible synthetic-texture data set from fitted BTF-SAR models.

    python scripts/generate_dataset.py MODEL.npz [MODEL2.npz ...] -o dataset/ -n 1000 --size 256 --seed 0

Each sample ``i`` is a pure function of ``(seed, i)`` (``torchbtf.TextureStream``): rerunning
with the same arguments rewrites the same files, and ``--start`` resumes an interrupted run.
Writes ``dataset/000000.png, ...`` and ``dataset/index.csv`` (index, model, cluster, angles).
"""
from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

from tqdm.auto import tqdm

from torchbtf import BTFSAR, TextureStream
from torchbtf.cli import save_texture
from torchbtf.io import atomic_open


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", help="model files written by `torchbtf fit`")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("-n", "--samples", type=int, default=100)
    ap.add_argument("--start", type=int, default=0, help="first sample index (resume)")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    models = [BTFSAR.load(p) for p in args.models]
    stream = TextureStream(models, size=(args.size, args.size), base_seed=args.seed)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in tqdm(range(args.start, args.start + args.samples), desc="samples"):
        s = stream.sample(i)
        save_texture(out / f"{i:06d}.png", s["image"], models[s["model"]].encoding)
        rows.append([i, s["model"], s["params_id"], *(f"{float(a):g}" for a in s["directions"])])
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["index", "model", "cluster", "theta_i", "phi_i", "theta_v", "phi_v"])
    w.writerows(rows)
    with atomic_open(out / f"index_{args.start:06d}.csv", "wb") as f:
        f.write(buf.getvalue().encode())
    print(f"wrote {len(rows)} samples to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
