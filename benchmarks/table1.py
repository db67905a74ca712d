"""The paper's Table 1, measured: SAR, CAR and GMRF (3D and 2D variants) side by side.

Setting (MODEL.md "The paper's Table 1"): "3 neighbours" — ``Support.nearest(3, kind="half")``
for SAR and GMRF (the symmetric half of the first-order neighbourhood, each offset standing
for ±s in the GMRF), ``Support.nearest(3, kind="causal")`` for CAR; analysis on an 800×800×3
training image, synthesis at 512×512×3; times are medians of repeated runs (after a warm-up).

Accuracy columns:

- ``recovery``: the params fitted to the training image, without their band-limit factor
  (``params.radial``: a filter on top of the Markov model; a re-fit of a field drawn with it
  splits its spectrum between coefficients and factor differently), are taken as a known
  model; an 800×800 field is synthesized from them, re-fitted with the same estimator, and the
  relative coefficient error
  ``‖â − a‖ / ‖a‖`` is reported (SAR's LS estimate is biased by design, MODEL.md).
- texture statistics of a 512×512 synthesis against the training image
  (:func:`torchbtf.metrics.texture_distance`): radially averaged power spectrum distance [dB],
  histogram W1 and mean-colour ΔE in CIE Lab. The row ``(training crops)`` compares two
  disjoint 512² crops of the training image itself: the floor a perfect model would reach.

The training image is a colour texture built from scikit-image's bundled grey textures
(gravel, grass, brick), resized to 800² and mixed into correlated RGB planes (no download).

Threads: one by default. The work is many small ops (the CAR recursion is ~1100 matmuls of
about 600×12 by 12×3) and memory-bound passes over 800² planes; on the 2-core development
machine, shared with other jobs, two intra-op threads were 2–5× slower than one (each op
waits for the slower thread). ``--threads 0`` keeps torch's default.

Run: ``python benchmarks/table1.py [--repeats 7 --threads N --json bench_out/table1.json]``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform

import numpy as np
import torch
from _util import median_time

from torchbtf.io import atomic_open
from torchbtf.models.base import UnstableModelError
from torchbtf.models.car import CAREstimator, CARSynthesizer
from torchbtf.models.gmrf import GMRFEstimator, GMRFSynthesizer
from torchbtf.models.sar import SAREstimator, SARSynthesizer
from torchbtf.support import Support

PAPER = {"SAR": (0.25, 1.35), "CAR": (0.55, 0.15), "GMRF": (3.9, 2.5)}  # analysis, synthesis [s]


def training_image(size: int = 800) -> torch.Tensor:
    """An 800×800×3 colour texture in [0, 1] from scikit-image's bundled grey textures."""
    from skimage import data
    from skimage.transform import resize

    planes = [resize(getattr(data, n)().astype(np.float64) / 255.0, (size, size), anti_aliasing=True)
              for n in ("gravel", "grass", "brick")]
    g = np.stack(planes)  # (3, H, W)
    mix = np.array([[0.6, 0.3, 0.1], [0.3, 0.5, 0.2], [0.2, 0.3, 0.5]])
    rgb = np.einsum("ij,jhw->ihw", mix, g)
    rgb = (rgb - rgb.mean((1, 2), keepdims=True)) * 1.3 + np.array([0.55, 0.45, 0.35])[:, None, None]
    return torch.from_numpy(np.clip(rgb, 0, 1)).float()[None]


def rows() -> list[dict]:
    """The compared configurations (all with stabilize=True: a real texture's fit may be invalid)."""
    half, causal = Support.nearest(3, planes=3, kind="half"), Support.nearest(3, planes=3, kind="causal")
    return [
        {"name": "SAR 3D", "paper": "SAR", "est": SAREstimator(half, spectral="3d", stabilize=True), "syn": SARSynthesizer()},
        {"name": "SAR 2D (pca2d)", "paper": "SAR", "est": SAREstimator(half, spectral="pca2d", stabilize=True),
         "syn": SARSynthesizer()},
        {"name": "CAR 3D", "paper": "CAR", "est": CAREstimator(causal, spectral="3d", stabilize=True), "syn": CARSynthesizer()},
        {"name": "CAR 2D (pca2d)", "paper": "CAR", "est": CAREstimator(causal, spectral="pca2d", stabilize=True),
         "syn": CARSynthesizer()},
        {"name": "GMRF 2D (pca2d)", "paper": "GMRF", "est": GMRFEstimator(half.diagonal(), stabilize=True),
         "syn": GMRFSynthesizer()},
    ]


def texture_stats(synth: torch.Tensor, train: torch.Tensor) -> dict[str, float]:
    from torchbtf.metrics import texture_distance

    d = texture_distance(synth.clamp(0, 1), train)
    return {k: float(v.reshape(-1)[0]) for k, v in d.items()}


def rel_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-300))


def measure(repeats: int = 7, size_train: int = 800, size_synth: int = 512) -> dict:
    x = training_image(size_train)
    out = []
    for r in rows():
        try:
            out.append(measure_row(r, x, repeats, size_train, size_synth))
        except UnstableModelError as e:  # report, don't hide: the row shows the failure
            out.append({"model": r["name"], "error": str(e)})
    crops = texture_stats(x[..., :512, :512], x[..., size_train - 512:, size_train - 512:])
    return {"rows": out, "floor": crops,
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpus": os.cpu_count(), "torch": torch.__version__, "threads": torch.get_num_threads()},
            "setting": {"train": size_train, "synth": size_synth, "repeats": repeats,
                        "neighbours": "Support.nearest(3): half for SAR/GMRF, causal for CAR"}}


def measure_row(r: dict, x: torch.Tensor, repeats: int, size_train: int, size_synth: int) -> dict:
    """Timings and accuracy of one configuration."""
    est, syn = r["est"], r["syn"]
    params = est(x)

    def synth_cold(p=params, syn=syn):
        if hasattr(syn, "clear_cache"):
            syn.clear_cache()  # time the whole synthesis, filter included
        return syn(p, (size_synth, size_synth), generator=torch.Generator().manual_seed(0))

    t_an = median_time(lambda: est(x), repeats)
    t_syn = median_time(synth_cold, repeats)
    # Accuracy: known model = the fitted params (no band factor); re-fit on a field it generated.
    known = params if params.radial is None else dataclasses.replace(
        params, radial=None, **({"radial_basis": None} if hasattr(params, "radial_basis") else {}))
    field = syn(known, (size_train, size_train), generator=torch.Generator().manual_seed(1))
    refit = est(field)
    stats = texture_stats(syn(params, (size_synth, size_synth), generator=torch.Generator().manual_seed(2)), x)
    pa, ps = PAPER[r["paper"]]
    return {"model": r["name"], "analysis_s": t_an, "synthesis_s": t_syn,
            "paper_analysis_s": pa, "paper_synthesis_s": ps,
            "speedup_analysis": pa / t_an, "speedup_synthesis": ps / t_syn,
            "recovery_rel_err": rel_error(refit.coef, params.coef),
            "shrink": float(params.shrink.reshape(-1)[0]) if params.shrink is not None else 1.0,
            "min_abs_det": float(params.stability()["min_abs_det"][0]), **stats}


def markdown(res: dict) -> str:
    lines = [("| model | analysis [s] | paper | paper/ours | synthesis [s] | paper | paper/ours | "
              "recovery rel. err | spectrum [dB] | hist W1 | ΔE | shrink |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if "error" in r:
            lines.append(f"| {r['model']} | failed: {r['error'][:150]} |" + " |" * 10)
            continue
        lines.append(f"| {r['model']} | {r['analysis_s']:.3f} | {r['paper_analysis_s']:.2f} | {r['speedup_analysis']:.1f}× | "
                     f"{r['synthesis_s']:.3f} | {r['paper_synthesis_s']:.2f} | {r['speedup_synthesis']:.1f}× | "
                     f"{r['recovery_rel_err']:.3f} | {r['spectrum_db']:.2f} | {r['histogram_w1']:.2f} | "
                     f"{r['delta_e']:.2f} | {r['shrink']:.3f} |")
    f = res["floor"]
    lines.append(f"| (training crops) | | | | | | | | {f['spectrum_db']:.2f} | {f['histogram_w1']:.2f} | {f['delta_e']:.2f} | |")
    lines.append("| GMRF 3D | n/a: a per-plane LS fit of a multispectral GMRF is not a valid field (torchbtf.models.gmrf) |"
                 + " |" * 10)
    m = res["machine"]
    lines.append("")
    lines.append(f"{m['processor'] or m['platform']}, {m['cpus']} CPUs, torch {m['torch']} ({m['threads']} threads); "
                 f"analysis {res['setting']['train']}²×3, synthesis {res['setting']['synth']}²×3, "
                 f"median of {res['setting']['repeats']} runs. Paper: 2 dual-core Pentium 2.8 GHz.")
    return "\n".join(lines)


def _write_atomic(path: str, text: str) -> None:
    with atomic_open(path) as f:
        f.write(text.encode())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (default 1; 0 keeps torch's default)")
    ap.add_argument("--json", default="bench_out/table1.json", help="where to write the results ('' for none)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = measure(args.repeats)
    print(markdown(res))
    ok = [r for r in res["rows"] if "error" not in r]
    car = next((r for r in ok if r["model"] == "CAR 3D"), None)
    gm = next((r for r in ok if r["model"].startswith("GMRF")), None)
    res["targets"] = {
        "faster_than_paper": len(ok) == len(res["rows"]) and all(
            r["analysis_s"] < r["paper_analysis_s"] and r["synthesis_s"] < r["paper_synthesis_s"] for r in ok),
        "car_synthesis_le_0.08s": car is not None and car["synthesis_s"] <= 0.08,
        "gmrf_analysis_le_0.1s": gm is not None and gm["analysis_s"] <= 0.1}
    print("\ntargets:", res["targets"])
    if args.json:
        _write_atomic(args.json, json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
