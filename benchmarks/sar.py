"""SAR benchmark: the paper's Table 1 setting against the irreducible FFT work.

Fit on 800×800×3 with "3 neighbours" (3 spatial offsets per plane pair, ``Support.nearest(3)``),
synthesis at 512×512×3, medians of repeated runs. Baseline: drawing the noise plus
rfft2 + irfft2 of the same planes (what any FFT synthesis must do).

    python benchmarks/sar.py [--threads N] [--repeats R]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, median_time, table

from torchbtf import SAREstimator, SARSynthesizer, Support

PAPER = {"analysis": 0.25, "synthesis": 1.35}
TARGETS = {"ls800": 0.040, "cached": 1.5, "cold": 3.0, "ml256": 3.0, "ml40": 0.5}


def training_image(size: int, dtype) -> torch.Tensor:
    """A real texture: scikit-image's wood (coffee crop), tiled/cropped to size², as a (1, 3, S, S) batch."""
    from torchbtf.textures import builtin_texture

    return builtin_texture(size=size).to(dtype)


def known_coef(support: Support) -> torch.Tensor:
    """The known coefficients of the ML rows (those of tests/test_sar.py)."""
    c = torch.zeros(1, support.num_terms, dtype=torch.float64)
    for k, (i, j, s) in enumerate(support.terms):
        c[0, k] = {(0, 1): 0.25, (0, -1): 0.1, (1, 0): 0.2}[s] if i == j else (0.03 if s[0] == 0 else -0.02)
    return c


def full1_coef(support: Support) -> torch.Tensor:
    """Known coefficients on ``Support.hierarchical(1, kind="full")`` (39 terms, stationary)."""
    c = torch.zeros(1, support.num_terms, dtype=torch.float64)
    for k, (i, j, s) in enumerate(support.terms):
        if i == j:
            c[0, k] = {(0, 1): 0.25, (0, -1): 0.1, (1, 0): 0.2, (-1, 0): 0.05}[s]
        else:
            c[0, k] = 0.4 if s == (0, 0) else (0.03 if s[0] == 0 else -0.02)
    return c


def known_field(support: Support, dtype, coef=None) -> torch.Tensor:
    from torchbtf import SARParams

    p = SARParams(known_coef(support) if coef is None else coef, torch.tensor([[1.0, 2.0, 0.5]], dtype=torch.float64),
                  torch.tensor([[0.5, 0.2, 0.1]], dtype=torch.float64), support)
    return SARSynthesizer()(p, (256, 256), generator=torch.Generator().manual_seed(2)).to(dtype)


def run(dtype, repeats: int) -> tuple[list, list]:
    """The rows of one dtype and whether each target was met."""
    name = str(dtype).replace("torch.", "")
    x800 = training_image(800, dtype)
    est = SAREstimator(Support.nearest(3, planes=3))
    t_ls = median_time(lambda: est(x800), repeats)
    params = est(x800)
    x256 = training_image(256, dtype)
    # ML needs a non-causal support (on a half support LS is already the exact ML): the
    # identifiable two-sided one of the tests, (0, ±1), (1, 0) per plane, (0, 1), (1, 0) across.
    ml_sup = Support({(i, j): [(0, 1), (1, 0), (0, -1)] if i == j else [(0, 1), (1, 0)]
                      for i in range(3) for j in range(3)}, 3)
    known = known_field(ml_sup, dtype)
    ml_est = SAREstimator(ml_sup, method="ml", stabilize=True)
    t_ml = median_time(lambda: ml_est(known), 3, warmup=0)
    ml_known = ml_est(known)
    ml_err = float((ml_known.coef.double() - known_coef(ml_sup)).abs().max())
    t_ml_wood = median_time(lambda: ml_est(x256), 1, warmup=0)
    ml_wood = ml_est(x256).info
    # The issue-12 target: 256²×3 with ~40 terms (the full order-1 support: 4 two-sided
    # offsets per plane pair + 3 one-way colour terms = 39), a known field; floor: the LS fit
    # of the same field (the normal equations every ML start needs).
    f1_sup = Support.hierarchical(1, planes=3, kind="full")
    f1 = known_field(f1_sup, dtype, full1_coef(f1_sup))
    f1_est = SAREstimator(f1_sup, method="ml")
    t_f1 = median_time(lambda: f1_est(f1), 3, warmup=1)
    f1_fit = f1_est(f1)
    f1_err = float((f1_fit.coef.double() - full1_coef(f1_sup)).abs().max())
    t_f1_ls = median_time(lambda: SAREstimator(f1_sup, stabilize=True)(f1), repeats)
    g = torch.Generator().manual_seed(0)
    syn = SARSynthesizer()
    size = (512, 512)

    def baseline():
        e = torch.randn(1, 3, *size, generator=g, dtype=dtype)
        return torch.fft.irfft2(torch.fft.rfft2(e), s=size)

    t_base = median_time(baseline, repeats)
    syn(params, size, generator=g)
    t_cached = median_time(lambda: syn(params, size, generator=g), repeats)

    def cold():
        syn.clear_cache()
        return syn(params, size, generator=g)

    t_cold = median_time(cold, repeats)
    rows = [
        [f"LS fit 800²×3 ({name})", f"{t_ls * 1e3:.1f} ms", f"{PAPER['analysis']} s", f"{PAPER['analysis'] / t_ls:.0f}×",
         f"≤ {TARGETS['ls800'] * 1e3:.0f} ms"],
        [(f"ML fit 256²×3, known non-causal SAR ({name}, {ml_known.info['iterations']} Newton it., "
          f"max coef error {ml_err:.4f})"), f"{t_ml:.2f} s", "–", "–", f"≤ {TARGETS['ml256']} s"],
        [(f"ML fit 256²×3, known full-1 SAR, {f1_sup.num_terms} terms ({name}, {f1_fit.info['iterations']} Newton "
          f"it., max coef error {f1_err:.4f})"), (f"{t_f1:.2f} s ({t_f1 / t_f1_ls:.2f}× its LS fit, "
         f"{t_f1_ls * 1e3:.1f} ms)"), "–", "–", f"≤ {TARGETS['ml40']} s"],
        [f"ML fit 256²×3, wood ({name}, {ml_wood['iterations']} it., converged={ml_wood['converged']})",
         f"{t_ml_wood:.2f} s", "–", "–", "–"],
        [f"baseline noise+rfft2+irfft2 512²×3 ({name})", f"{t_base * 1e3:.1f} ms", "–", "–", "–"],
        [f"synthesis 512²×3 cached filter ({name})", f"{t_cached * 1e3:.1f} ms ({t_cached / t_base:.2f}× base)",
         f"{PAPER['synthesis']} s", f"{PAPER['synthesis'] / t_cached:.0f}×", f"≤ {TARGETS['cached']}× base"],
        [f"synthesis 512²×3 cold ({name})", f"{t_cold * 1e3:.1f} ms ({t_cold / t_base:.2f}× base)",
         f"{PAPER['synthesis']} s", f"{PAPER['synthesis'] / t_cold:.0f}×", f"≤ {TARGETS['cold']}× base"],
    ]
    checks = [t_ls <= TARGETS["ls800"], t_cached <= TARGETS["cached"] * t_base,
              t_cold <= TARGETS["cold"] * t_base, t_ml <= TARGETS["ml256"], t_f1 <= TARGETS["ml40"]]
    return rows, checks


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"# SAR benchmark ({machine()})\n")
    rows, checks = [], []
    for dtype in (torch.float32, torch.float64):
        r, c = run(dtype, args.repeats)
        rows += r
        checks += c
    print(table(rows, ["step", "ours (median)", "paper", "paper/ours", "target"]))
    print(f"\ntargets met: {sum(checks)}/{len(checks)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
