"""Numerical-stability report: every factor model under stress inputs and parameters.

For each case and model the table gives the outcome: ``ok`` with the fitted model's
``min |det Λ|`` (GMRF: the minimum spectral denominator) and a finiteness check of a synthesis,
or the error class and the head of its message. Anything that is neither a clear error
(ValueError / UnstableModelError / MemoryError) nor a finite result is flagged ``BAD``.
Time is the wall time of the case (fit + a 32² synthesis, or the synthesis alone).

    python benchmarks/stress.py [--threads N] [--large 8192] [--skip-large]

Large outputs: SAR synthesis at ``--large``² × 1 and × 3 planes, float32, with the time and the
growth of the process's peak resident memory (``resource.getrusage``).
"""
from __future__ import annotations

import argparse
import math
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, table

from torchbtf import (
    SARParams,
    SARSynthesizer,
    Support,
    collapse,
    laplacian_pyramid,
)
from torchbtf.models.car import CAREstimator, CARParams, CARSynthesizer
from torchbtf.models.gmrf import GMRFEstimator, GMRFParams, GMRFSynthesizer
from torchbtf.models.sar import SAREstimator
from torchbtf.textures import builtin_texture

CLEAR = (ValueError, MemoryError)  # UnstableModelError is a ValueError


def estimators() -> dict[str, Callable[[], torch.nn.Module]]:
    return {
        "sar-ls": lambda: SAREstimator(Support.nearest(3, planes=3), stabilize=True),
        "sar-ml": lambda: SAREstimator(Support.hierarchical(1, planes=3, instantaneous=False), method="ml",
                                       stabilize=True, max_iter=30),
        "sar-pca2d": lambda: SAREstimator(Support.nearest(3, planes=3), spectral="pca2d", stabilize=True),
        "car": lambda: CAREstimator(stabilize=True),
        "gmrf": lambda: GMRFEstimator(stabilize=True),
    }


SYNTH = {"sar": SARSynthesizer, "car": CARSynthesizer, "gmrf": GMRFSynthesizer}


def images(size: int = 32) -> dict[str, torch.Tensor]:
    """Stress inputs ``(1, 3, H, W)``."""
    g = torch.Generator().manual_seed(0)
    wood = builtin_texture(size=size, dtype=torch.float64)
    noise = torch.rand(1, 3, size, size, generator=g, dtype=torch.float64)
    out = {
        "texture f64": wood,
        "texture f32": wood.float(),
        "constant": torch.full((1, 3, size, size), 0.5, dtype=torch.float64),
        "near-constant 1e-9 f64": 0.5 + 1e-9 * noise,
        "near-constant 1e-6 f32": (0.5 + 1e-6 * noise).float(),
        "tiny range x1e-30 f64": wood * 1e-30,
        "tiny range x1e-20 f32": (wood * 1e-20).float(),
        "huge range x1e30 f64": wood * 1e30,
        "huge range x1e30 f32": (wood * 1e30).float(),
        "plane variance 1e-8": torch.cat([wood[:, :2], 0.5 + 1e-4 * (noise[:, 2:] - 0.5) * math.sqrt(12)], 1),
        "saturated 8-bit (10% of R at 255)": (wood * 1.2).clamp(0, 1).mul(255).round().div(255).float(),
        "saturated 8-bit (R 100%, G 31%)": (wood * 2).clamp(0, 1).mul(255).round().div(255).float(),
        "one plane saturated": torch.cat([wood[:, :2], torch.ones_like(wood[:, :1])], 1).float(),
        "collinear planes": wood[:, :1].expand(-1, 3, -1, -1).contiguous(),
        "8x8 input": wood[..., :8, :8],
        "4x4 input": wood[..., :4, :4],
        "NaN pixel": wood.clone().index_put_((torch.tensor([0]), torch.tensor([1]), torch.tensor([3]),
                                              torch.tensor([4])), torch.tensor(math.nan, dtype=torch.float64)),
        "Inf pixel": wood.clone().index_put_((torch.tensor([0]), torch.tensor([0]), torch.tensor([0]),
                                              torch.tensor([0])), torch.tensor(math.inf, dtype=torch.float64)),
    }
    return out


def validity(params) -> float:
    st = params.stability()
    return float(st.get("min_abs_det", st.get("min_denominator")).min())


def outcome(fn: Callable[[], object]) -> tuple[str, float]:
    t = time.perf_counter()
    try:
        msg = fn()
    except CLEAR as e:
        msg = f"{type(e).__name__}: {str(e)[:70]}"
    except Exception as e:  # noqa: BLE001 - the report must show unexpected errors, not stop
        msg = f"BAD {type(e).__name__}: {str(e)[:70]}"
    return msg, time.perf_counter() - t


def fit_case(make, x: torch.Tensor, model: str) -> str:
    params = make()(x)
    bad = [k for k, v in params._tensor_fields().items() if not bool(torch.isfinite(v).all())]
    if bad:
        return f"BAD non-finite params {bad}"
    y = SYNTH[model.split("-")[0]]()(params, (32, 32), generator=torch.Generator().manual_seed(0))
    fin = bool(torch.isfinite(y).all())
    return f"{'ok' if fin else 'BAD'} min|det|={validity(params):.3g} finite={fin} std={float(y.std()):.3g}"


def synth_case(params, size=(64, 64)) -> str:
    y = SYNTH[params.model]()(params, size, generator=torch.Generator().manual_seed(0))
    fin = bool(torch.isfinite(y).all())
    return f"{'ok' if fin else 'BAD'} min|det|={validity(params):.3g} finite={fin} max|y|={float(y.abs().max()):.3g}"


def one_plane(model: str, coef: list[float], offsets) -> object:
    sup = Support({(0, 0): offsets}, planes=1)
    c = torch.tensor([coef], dtype=torch.float64)
    one, zero = torch.ones(1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
    if model == "sar":
        return SARParams(coef=c, sigma2=one, mean=zero, support=sup)
    if model == "car":
        return CARParams(coef=c, noise_cov=one[:, :, None], mean=zero, support=sup)
    return GMRFParams(coef=c, sigma2=one, mean=zero, support=sup)


def near_unstable_cases() -> list[tuple[str, str, object]]:
    """One-plane models at distance eps from the stability boundary (min |det| ≈ eps)."""
    out = []
    for eps in (1e-3, 1e-6, 1e-9, 1e-12, 0.0):
        out.append((f"near-unstable eps={eps:g}", "sar", lambda e=eps: one_plane("sar", [1 - e], [(0, 1)])))
        out.append((f"near-unstable eps={eps:g}", "car", lambda e=eps: one_plane("car", [1 - e], [(0, -1)])))
        out.append((f"near-unstable eps={eps:g}", "gmrf", lambda e=eps: one_plane("gmrf", [0.5 - e / 2], [(0, 1)])))
    out.append(("beyond boundary (|a| = 1.5)", "sar", lambda: one_plane("sar", [1.5], [(0, 1)])))
    out.append(("beyond boundary (|a| = 1.5)", "car", lambda: one_plane("car", [1.5], [(0, -1)])))
    out.append(("beyond boundary (a = 0.75)", "gmrf", lambda: one_plane("gmrf", [0.75], [(0, 1)])))
    return out


def divergence_rows() -> list[list]:
    """float32 against float64: the same params and noise; relative RMS difference."""
    rows = []
    wood = builtin_texture(size=64, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    for label, params in [("wood fit", SAREstimator(Support.nearest(3, planes=3), stabilize=True)(wood)),
                          ("near-unstable eps=1e-4", one_plane("sar", [1 - 1e-4], [(0, 1)])),
                          ("near-unstable eps=1e-6", one_plane("sar", [1 - 1e-6], [(0, 1)]))]:
        C = params.channels
        noise = torch.randn(1, C, 256, 256, generator=g, dtype=torch.float64)
        y64 = SARSynthesizer()(params, (256, 256), noise=noise)
        y32 = SARSynthesizer()(params.to(torch.float32), (256, 256), noise=noise.float())
        d = (y32.double() - y64).pow(2).mean().sqrt() / (y64 - y64.mean()).pow(2).mean().sqrt()
        rows.append([f"f32 vs f64: {label}", "sar", f"rel RMS diff {float(d):.2e}, cond={float(params.stability()['cond'].max()):.3g}", "-"])
    # Estimation: f32 input vs f64 input (the estimator works in float64 inside).
    for name, make in estimators().items():
        p64, p32 = make()(wood), make()(wood.float())
        d = float((p32.coef.double() - p64.coef).abs().max())
        rows.append(["f32 vs f64 fit: wood", name, f"max |Δcoef| {d:.2e}", "-"])
    return rows


def large_rows(n: int) -> list[list]:
    rows = []
    wood = builtin_texture(size=64)
    for C in (1, 3):
        x = wood[:, :C]
        params = SAREstimator(Support.nearest(3, planes=C), stabilize=True)(x)
        syn = SARSynthesizer(cache_size=0)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t = time.perf_counter()
        try:
            y = syn(params, (n, n), generator=torch.Generator().manual_seed(0))
            dt = time.perf_counter() - t
            fin = bool(torch.isfinite(y).all())
            msg = f"{'ok' if fin else 'BAD'} finite={fin}, output {y.numel() * y.element_size() / 2**20:.0f} MiB"
            del y
        except MemoryError as e:
            dt, msg = time.perf_counter() - t, f"MemoryError: {str(e)[:60]}"
        except RuntimeError as e:  # torch reports allocation failures as RuntimeError
            dt, msg = time.perf_counter() - t, f"RuntimeError: {str(e)[:60]}"
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        rows.append([f"large output {n}²×{C} f32", "sar", f"{msg}, peak RSS +{(peak - before) / 1024:.0f} MiB",
                     f"{dt:.2f}"])
    return rows


def pyramid_rows() -> list[list]:
    rows = []
    g = torch.Generator().manual_seed(0)
    for label, x, levels in [("pyramid 1e-30 scale f64", 1e-30 * torch.rand(1, 3, 37, 20, generator=g, dtype=torch.float64), 4),
                             ("pyramid 1e30 scale f32", (1e30 * torch.rand(1, 3, 64, 64, generator=g)), 5),
                             ("pyramid 1x1 .. 2x3", torch.rand(1, 1, 2, 3, generator=g, dtype=torch.float64), 2),
                             ("pyramid NaN pixel", torch.full((1, 1, 8, 8), math.nan), 2)]:
        def run(x=x, levels=levels):
            y = collapse(laplacian_pyramid(x, levels))
            err = float((y - x).abs().max() / x.abs().max())
            fin = bool(torch.isfinite(y).all())
            return f"{'ok' if fin and err < 1e-5 else 'BAD'} rel err {err:.2e} finite={fin}"
        msg, dt = outcome(run)
        rows.append([label, "pyramid", msg, f"{dt:.3f}"])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--large", type=int, default=8192)
    ap.add_argument("--skip-large", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"# Stress report ({machine()}; shared machine: times are indicative)\n")
    rows = []
    for case, x in images().items():
        for name, make in estimators().items():
            msg, dt = outcome(lambda make=make, x=x, name=name: fit_case(make, x, name))
            rows.append([case, name, msg, f"{dt:.3f}"])
    for case, model, make in near_unstable_cases():
        msg, dt = outcome(lambda make=make: synth_case(make()))
        rows.append([case, model, msg, f"{dt:.3f}"])
    for size in [(1, 1), (1, 7), (8, 8)]:
        for model in ("sar", "car", "gmrf"):
            offs = [(0, -1)] if model == "car" else [(0, 1)]
            msg, dt = outcome(lambda m=model, o=offs, sz=size: synth_case(one_plane(m, [0.3], o), sz))
            rows.append([f"small output {size[0]}x{size[1]}", model, msg, f"{dt:.3f}"])
    rows += pyramid_rows()
    rows += divergence_rows()
    if not args.skip_large:
        rows += large_rows(args.large)
    print(table(rows, ["case", "model", "outcome", "time [s]"]))
    bad = [r for r in rows if "BAD" in r[2]]
    print(f"\n{len(rows)} cases, {len(bad)} flagged BAD")
    return 0


if __name__ == "__main__":
    sys.exit(main())
