"""Factor models on real photographed textures, native and band-limited: the accuracy yardstick.

Eight texture crops that ship with scikit-image (:data:`torchbtf.textures.REAL_TEXTURES`),
each in four versions (:data:`torchbtf.textures.DEGRADATIONS`: native, bicubic 2× upsampled,
Gaussian blur σ = 1.5 px, JPEG quality 60; all re-quantised to 8 bits), are fitted by

- ``sar``: :class:`torchbtf.SAREstimator` with its defaults (``stabilize=True``),
- ``ms3``: :class:`torchbtf.MultiscaleModel` with 3 levels of the default SAR,
- ``car``, ``gmrf``: :class:`torchbtf.CAREstimator` / :class:`torchbtf.GMRFEstimator`
  with their defaults (``stabilize=True``),

and synthesized at the exemplar's size with 4 seeds (their synthesizers' defaults: random-phase
noise, ``noise_kind="phase"``). Per case it measures:

- **std ratio**: per plane (RGB, or grey), the synthesis std over the exemplar's, mean over the
  seeds; a case's figure is its worst plane (the one farthest from 1); also counted over 32
  seeds (the same seeds 0, 1, ... in every case; with Gaussian draws, 4 draws of a field whose
  power sits in a few low frequencies spread by 5-10 %);
- **spec** [dB], **W1** [Lab], **ΔE**: :mod:`torchbtf.metrics` distances to the exemplar,
  mean over the seeds;
- **spec⊂** [dB]: the same distance for the central exemplar-sized crop of a synthesis 4× the
  exemplar's size: a crop of the synthesized material measured as the exemplar (a crop of the
  photographed one) is, the like-for-like comparison;
- **spec°** [dB]: the spectrum distance with each image's border treated differently: the
  Moisan periodic component for a crop (the exemplar, the floor's crop, a CAR recursion), none
  for a torus synthesis (SAR, ms3, GMRF, the CAR's spectral draw, the references). It compares
  a torus synthesis' raw periodogram with the exemplar's Moisan spectrum, which is not the
  material's density but its image under the Moisan operator
  (:func:`torchbtf.models.spectral.moisan_crop_density`: on a blurred crop the border jumps'
  leakage lifts the highest rings by 2-4 dB); the models that fit that operator (the SAR's and
  GMRF's grey band fits) score worse here by design;
- **bytes**: the model as stored: float32 parameter tensors plus the JSON of its supports;
- **fit** [ms]: median of 3 fits, one thread.

Beside them, two references measured in the same run:

- **floor**: the distances between the exemplar and a disjoint crop of the same material in the
  same version (what natural variation of the material alone gives);
- **Gaussian limit** (``gauss``): a random-phase synthesis from the periodogram of the
  exemplar's periodic component, the same random phase in every plane: what an
  unrestricted stationary Gaussian field reaches, the ceiling of SAR/CAR/GMRF;
- **Gaussian draw** (``gdraw``): a draw of the stationary Gaussian field whose density *is* that
  periodogram (complex Gaussian noise instead of a unit-modulus phase): the random-phase
  reference copies the exemplar's periodogram exactly, a random field's draw has periodogram
  noise of its own (about 4.3/sqrt(n) dB on a ring of n independent frequencies), so this is
  the per-draw ceiling of any stationary Gaussian model on the spectrum distance.

Also printed: the SAR fit time on a 256² colour crop (1 thread, median of 7), beside a plain
``rfft2`` of the same image measured in the same run.

    python benchmarks/real_textures.py [--quick] [--models sar,car] [--textures brick,moon]
                                       [--md docs/real_textures.md] [--png docs/real_textures.png]

The full run writes ``docs/real_textures.md`` and ``docs/real_textures.png`` (contact sheet: per
row, a texture native or blurred: exemplar | each model | Gaussian limit); ``--quick`` (3 textures, native and upsample2, 2
seeds) writes nothing unless ``--md``/``--png`` are given.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, median_time, table

import torchbtf
from torchbtf import metrics
from torchbtf.io import atomic_path
from torchbtf.metrics import _periodic_component
from torchbtf.models.base import state_nbytes
from torchbtf.textures import DEGRADATIONS, REAL_TEXTURES, real_texture

MODELS = ("sar", "ms3", "car", "gmrf")
SIZE = 96
LOW, HIGH = 0.9, 1.1


# ---------------------------------------------------------------------------- references
def gaussian_draw(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A draw of the stationary Gaussian field whose density is the exemplar's periodogram.

    As :func:`random_phase` with the unit-modulus phase replaced by the DFT of white noise over
    ``sqrt(N)`` (modulus Rayleigh, mean power 1): the same expected periodogram, with the
    sampling noise every Gaussian field's draw has. Shape: ``(1, C, H, W) -> (1, C, H, W)``.
    """
    u = _periodic_component(x.to(torch.float64))
    mean = u.mean(dim=(-2, -1), keepdim=True)
    f = torch.fft.fft2(u - mean)
    noise = torch.randn(x.shape[-2:], generator=generator, dtype=torch.float64)
    return (torch.fft.ifft2(f * torch.fft.fft2(noise) / math.sqrt(noise.numel())).real + mean).to(x.dtype)


def random_phase(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random-phase synthesis: the exemplar's DFT modulus, one random (Hermitian) phase for all planes.

    The modulus is that of the exemplar's periodic component (Moisan: the raw periodogram of a
    non-periodic crop carries the border jumps as a cross of spurious power at high
    frequencies). That component lacks the smooth part (a gradient across the crop), so its std
    is below the exemplar's: its std ratio is printed too.
    Shape: ``(1, C, H, W) -> (1, C, H, W)``.
    """
    u = _periodic_component(x.to(torch.float64))
    mean = u.mean(dim=(-2, -1), keepdim=True)
    f = torch.fft.fft2(u - mean)
    noise = torch.randn(x.shape[-2:], generator=generator, dtype=torch.float64)
    phase = torch.fft.fft2(noise)
    phase = phase / phase.abs().clamp_min(1e-300)
    return (torch.fft.ifft2(f * phase).real + mean).to(x.dtype)


# ---------------------------------------------------------------------------- models
class Model:
    """Uniform fit/sample/bytes over the factor models and the multiscale model."""

    def __init__(self, name: str):
        self.name = name
        if name == "ms3":
            self.m = torchbtf.MultiscaleModel(levels=3, factor="sar", stabilize=True)
        else:
            self.m = torchbtf.factor_model(name, stabilize=True)

    def fit(self, x):
        return self.m.fit(x)

    def sample(self, p, size, generator):
        return self.m.sample(p, size, generator=generator)

    def periodic(self, p) -> bool:
        """Whether the synthesis is a torus field (a seamless tile: no border to treat)."""
        if self.name != "car":
            return True
        from torchbtf.models.car import car_synthesis_method

        return bool(car_synthesis_method(p.coef.to(torch.float64), p.support).all())


def _metrics(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    d = metrics.texture_distance(a.clamp(0, 1), b)
    return {k: float(v.mean()) for k, v in d.items()}


def _stds(x: torch.Tensor) -> torch.Tensor:
    return x.to(torch.float64).std(dim=(-2, -1)).flatten()


def _spec_own(y: torch.Tensor, px: torch.Tensor, periodic: bool) -> float:
    """Spectrum distance [dB] of ``y`` to the exemplar's profile ``px`` (Moisan window), ``y``'s
    own border treated as it needs: none for a torus synthesis (see the module docstring)."""
    py = metrics.radial_power_spectrum(y.clamp(0, 1), px.shape[-1], window="none" if periodic else "periodic")
    return float(torch.sqrt(((py - px) ** 2).mean(-1)).mean())


STD_SEEDS = 32


def evaluate(name: str, deg: str, models: list[str], seeds: int) -> dict:
    x = real_texture(name, deg, SIZE, crop=0, dtype=torch.float32)
    other = real_texture(name, deg, SIZE, crop=1, dtype=torch.float32)
    out: dict = {"texture": name, "degradation": deg, "exemplar": x, "planes": x.shape[1]}
    px = metrics.radial_power_spectrum(x, min(16, SIZE // 4))
    out["floor"] = _metrics(other, x)
    out["floor"]["spec_own"] = _spec_own(other, px, False)
    for ref, draw in (("gauss", random_phase), ("gdraw", gaussian_draw)):
        gs = [draw(x, torch.Generator().manual_seed(100 + s)) for s in range(seeds)]
        g = {k: statistics.fmean(_metrics(y, x)[k] for y in gs) for k in ("spectrum_db", "histogram_w1", "delta_e")}
        g["spec_own"] = statistics.fmean(_spec_own(y, px, True) for y in gs)
        g["std_ratio"] = (torch.stack([_stds(y) for y in gs]).mean(0) / _stds(x)).tolist()
        out[ref] = g
        if ref == "gauss":
            out["gauss_img"] = gs[0]
    sx = _stds(x)
    for mname in models:
        model = Model(mname)
        try:
            p = model.fit(x)
            t_fit = median_time(lambda model=model: model.fit(x), repeats=3, warmup=0)
            ys = [model.sample(p, x.shape[-2:], torch.Generator().manual_seed(s)) for s in range(max(seeds, STD_SEEDS))]
        except (ValueError, RuntimeError) as e:  # an unstable fit is a result too
            out[mname] = {"error": f"{type(e).__name__}: {str(e)[:80]}"}
            continue
        many, ys = ys, ys[:seeds]
        ms = [_metrics(y, x) for y in ys]
        r = {k: statistics.fmean(m[k] for m in ms) for k in ms[0]}
        h, w = x.shape[-2:]
        big = [model.sample(p, (4 * h, 4 * w), torch.Generator().manual_seed(s)) for s in range(seeds)]
        r["spec_crop"] = statistics.fmean(_metrics(y[..., h:2 * h, w:2 * w], x)["spectrum_db"] for y in big)
        per = model.periodic(p)
        r["spec_own"] = statistics.fmean(_spec_own(y, px, per) for y in ys)
        ratio = (torch.stack([_stds(y) for y in ys]).mean(0) / sx).tolist()
        ratio32 = (torch.stack([_stds(y) for y in many]).mean(0) / sx).tolist()
        r.update(std_ratio=ratio, std_ratio32=ratio32, bytes=state_nbytes(p), fit_ms=1e3 * t_fit, img=ys[0])
        out[mname] = r
    return out


def worst(ratios: list[float]) -> float:
    return max(ratios, key=lambda v: abs(math.log(max(v, 1e-12))))


# ---------------------------------------------------------------------------- report
def fit_time_256() -> str:
    x = real_texture("immunohistochemistry", "native", 256, crop=0, dtype=torch.float32)
    est = torchbtf.SAREstimator(stabilize=True)
    # The previous default (fixed 10-offset support, crop as it is, 1.5x variance guard).
    old = torchbtf.SAREstimator(stabilize=True, support_bytes=None, periodize=False, calibrate=False,
                                max_variance_ratio=1.5)
    t_fit = median_time(lambda: est(x), repeats=7, warmup=2)
    t_old = median_time(lambda: old(x), repeats=7, warmup=2)
    t_fft = median_time(lambda: torch.fft.rfft2(x.double()), repeats=7, warmup=2)
    return (f"SAR fit (defaults, stabilize=True) at 256x256x3, 1 thread: **{1e3 * t_fit:.1f} ms** "
            f"(median of 7); in the same run: the previous default (fixed 10-offset support, no "
            f"periodization or calibration) {1e3 * t_old:.1f} ms (ratio {t_fit / t_old:.2f}), one float64 "
            f"rfft2 of the image {1e3 * t_fft:.2f} ms (ratio {t_fit / t_fft:.0f}x)")


def summarise(results: list[dict], models: list[str], degs: list[str]) -> tuple[str, str]:
    """(summary table, per-case table) as markdown."""
    rows = []
    for deg in degs:
        rs = [r for r in results if r["degradation"] == deg]
        for ref in ("floor", "gauss", "gdraw"):
            v = [r[ref] for r in rs]
            std = "" if ref == "floor" else f"{min(min(r[ref]['std_ratio']) for r in rs):.2f}–" \
                f"{max(max(r[ref]['std_ratio']) for r in rs):.2f}"
            rows.append([deg, ref, std, "", "", f"{statistics.median(m['spectrum_db'] for m in v):.2f}", "",
                         f"{statistics.median(m['spec_own'] for m in v):.2f}",
                         f"{statistics.median(m['histogram_w1'] for m in v):.2f}",
                         f"{statistics.median(m['delta_e'] for m in v):.2f}", "", ""])
        for m in models:
            ok = [r[m] for r in rs if "error" not in r[m]]
            fails = len(rs) - len(ok)
            if not ok:
                rows.append([deg, m, "", f"{fails} errors", "", "", "", "", "", "", "", ""])
                continue
            allr = [v for o in ok for v in o["std_ratio"]]
            out = sum(any(not LOW <= v <= HIGH for v in o["std_ratio"]) for o in ok) + fails
            out32 = sum(any(not LOW <= v <= HIGH for v in o["std_ratio32"]) for o in ok) + fails
            r32 = [v for o in ok for v in o["std_ratio32"]]
            rows.append([deg, m, f"{min(allr):.2f}–{max(allr):.2f}", f"{out}/{len(rs)}",
                         f"{out32}/{len(rs)} ({min(r32):.2f}–{max(r32):.2f})",
                         f"{statistics.median(o['spectrum_db'] for o in ok):.2f}",
                         f"{statistics.median(o['spec_crop'] for o in ok):.2f}",
                         f"{statistics.median(o['spec_own'] for o in ok):.2f}",
                         f"{statistics.median(o['histogram_w1'] for o in ok):.2f}",
                         f"{statistics.median(o['delta_e'] for o in ok):.2f}",
                         f"{statistics.median(o['bytes'] for o in ok):.0f} / {max(o['bytes'] for o in ok)}",
                         f"{statistics.median(o['fit_ms'] for o in ok):.1f}"])
    summary = table(rows, ["version", "model", "std ratio range", "cases outside 0.9–1.1",
                           f"outside, {STD_SEEDS} seeds (range)", "median spec [dB]", "median spec⊂ [dB]",
                           "median spec° [dB]",
                           "median W1", "median ΔE", "bytes med / max", "fit [ms]"])
    rows = []
    for r in results:
        for m in models:
            o = r[m]
            if "error" in o:
                rows.append([r["texture"], r["degradation"], m, o["error"], "", "", "", "", "", "", "", "", "", ""])
                continue
            rows.append([r["texture"], r["degradation"], m, f"{worst(o['std_ratio']):.3f}",
                         f"{worst(o['std_ratio32']):.3f}",
                         f"{o['spectrum_db']:.2f}", f"{o['spec_crop']:.2f}", f"{o['spec_own']:.2f}",
                         f"{o['histogram_w1']:.2f}",
                         f"{o['delta_e']:.2f}", f"{r['floor']['spectrum_db']:.2f}", f"{r['gauss']['spectrum_db']:.2f}",
                         f"{r['gdraw']['spectrum_db']:.2f}", o["bytes"]])
    cases = table(rows, ["texture", "version", "model", "worst std ratio", f"worst, {STD_SEEDS} seeds", "spec [dB]",
                         "spec⊂ [dB]", "spec° [dB]", "W1", "ΔE", "floor spec", "gauss spec", "gdraw spec", "bytes"])
    return summary, cases


SHEET_VERSIONS = ("native", "blur")
TILE = 64


def contact_sheet(results: list[dict], models: list[str], path: str) -> None:
    """Rows: each texture, native and blurred; columns: exemplar | each model | Gaussian limit.

    Tiles are the central 64² of each 96² image (the file stays small).
    """
    from PIL import Image, ImageDraw

    o = (SIZE - TILE) // 2

    def tile(x):
        if x is None:
            return np.full((TILE, TILE, 3), 255, np.uint8)
        x = x[0, :, o:o + TILE, o:o + TILE].clamp(0, 1)
        if x.shape[0] == 1:
            x = x.expand(3, -1, -1)
        return (x.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)

    gap = 2
    rows = []
    for r in results:
        if r["degradation"] not in SHEET_VERSIONS:
            continue
        cells = [tile(r["exemplar"])] + [tile(r[m].get("img")) for m in models] + [tile(r["gauss_img"])]
        row = np.full((TILE, len(cells) * (TILE + gap), 3), 255, np.uint8)
        for k, c in enumerate(cells):
            row[:, k * (TILE + gap):k * (TILE + gap) + TILE] = c
        rows.append(row)
        rows.append(np.full((gap, row.shape[1], 3), 255, np.uint8))
    head = np.full((14, rows[0].shape[1], 3), 255, np.uint8)
    img = Image.fromarray(np.concatenate([head] + rows, 0))
    draw = ImageDraw.Draw(img)
    for k, label in enumerate(["exemplar"] + models + ["gauss"]):
        draw.text((k * (TILE + gap) + 2, 1), label, fill=(0, 0, 0))
    with atomic_path(path, suffix=".png") as tmp:
        img.save(tmp, format="PNG")


BEFORE = Path(__file__).resolve().parent.parent / "docs" / "real_textures_before.md"


def _before() -> list[str]:
    """The summary measured on the release before this yardstick's fixes (kept for comparison)."""
    if not BEFORE.exists():
        return []
    return ["## Before (the first release's defaults, measured by this script)", "",
            BEFORE.read_text().strip(), ""]


DOCS = Path(__file__).resolve().parent.parent / "docs"
NOTES = (("Ninth round: the Moisan rounds for every model and size, in closed form; every draw at its power",
          DOCS / "real_textures_ninth.md"),
         ("Eighth round: held-out crops; the smooth share, ring-matched draws, the tile's Moisan view",
          DOCS / "real_textures_heldout.md"),
         ("Seventh round: the 256² fit's time", DOCS / "real_textures_speed.md"),
         ("Sixth round: random-phase draws, the CAR's variance target, calibration on the crop's lattice",
          DOCS / "real_textures_phase.md"),
         ("Fifth round: concentrated densities, and the coherent multiscale default", DOCS / "real_textures_spread.md"),
         ("Fourth round: the crop's Moisan spectrum as the band fits' target", DOCS / "real_textures_moisan.md"),
         ("Third round: the SAR's colour matrix band factor", DOCS / "real_textures_colour_band.md"),
         ("Second round: CAR, GMRF, ms3, the references", DOCS / "real_textures_round2.md"),
         ("Band-limit factor (SAR)", DOCS / "real_textures_band_limit.md"))


def _notes() -> list[str]:
    """The changes' before/after, held-out checks and findings (kept beside the generated tables)."""
    out = []
    for title, path in NOTES:
        if path.exists():
            out += [f"## {title}", "", path.read_text().strip(), ""]
    return out


def main(argv=None) -> None:
    global SIZE
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 textures, native and upsample2, 2 seeds")
    ap.add_argument("--models", default=",".join(MODELS), help=f"comma list from {MODELS}")
    ap.add_argument("--textures", default=None, help="comma list (default: all 8)")
    ap.add_argument("--degradations", default=None, help=f"comma list from {DEGRADATIONS}")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--md", default=None)
    ap.add_argument("--png", default=None)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--size", type=int, default=SIZE,
                    help=f"crop size (default {SIZE}; at other sizes the textures whose two crops do not fit are "
                         "skipped and nothing is written unless --md/--png are given)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    SIZE = a.size
    models = [m for m in a.models.split(",") if m]
    if bad := [m for m in models if m not in MODELS]:
        ap.error(f"unknown models {bad}; choose from {MODELS}")
    texs = a.textures.split(",") if a.textures else (["brick", "coffee", "gravel"] if a.quick else list(REAL_TEXTURES))
    degs = a.degradations.split(",") if a.degradations else (["native", "upsample2"] if a.quick else list(DEGRADATIONS))
    seeds = a.seeds or (2 if a.quick else 4)
    write = not a.no_write and not a.quick and a.size == 96
    md = a.md or ("docs/real_textures.md" if write else None)
    png = a.png or ("docs/real_textures.png" if write else None)

    t0 = time.perf_counter()
    results, skipped = [], []
    for n in texs:
        try:
            results += [evaluate(n, d, models, seeds) for d in degs]
        except ValueError as e:  # a crop that does not fit its source at this size
            if "does not fit" not in str(e):
                raise
            skipped.append(n)
    texs = [n for n in texs if n not in skipped]
    summary, cases = summarise(results, models, degs)
    timing = fit_time_256()
    wall = time.perf_counter() - t0
    text = "\n".join([
        "# Factor models on real textures (benchmarks/real_textures.py)", "",
        (f"{len(texs)} textures × {len(degs)} versions, {SIZE}² crops, {seeds} seeds; {machine()}; "
         f"run took {wall:.0f} s (timings under the load of other processes: compare ratios)."
         + (f" Skipped (their crops do not fit at {SIZE}²): {', '.join(skipped)}." if skipped else "")), "",
        ("std ratio: per plane synthesis / exemplar std, mean of the seeds (range over all planes and "
         f"textures; a case is outside when any plane is), also over {STD_SEEDS} seeds. spec/W1/ΔE: medians "
         "over textures of the mean over seeds; spec⊂: spec of the central crop of a 4x larger synthesis (a "
         "crop measured as the exemplar is); spec°: a torus synthesis' raw periodogram against the exemplar's "
         "Moisan spectrum (module docstring). floor: a disjoint "
         "crop of the same material; gauss: random-phase synthesis from the exemplar's periodogram (the "
         "Gaussian limit); gdraw: a Gaussian draw with that periodogram as density (the per-draw ceiling "
         "of a stationary Gaussian model)."), "",
        summary, "", timing, "", *_notes(), *_before(), "## Per case", "", cases, ""])
    print(text)
    if md:
        with atomic_path(md, suffix=".md") as tmp, open(tmp, "w") as f:
            f.write(text)
    if png and any(r["degradation"] in SHEET_VERSIONS for r in results):
        contact_sheet(results, models, png)


if __name__ == "__main__":
    main()
