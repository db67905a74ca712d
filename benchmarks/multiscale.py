"""Multiscale synthesis: the single level, the paper's independent levels and the coherent blend.

    python benchmarks/multiscale.py [--draws 4] [--quick]

Prints markdown tables:

1. spectrum distance (``metrics.power_spectrum_distance``, dB) of ``levels=1`` (the plain
   SAR), ``levels=1`` with the coherent mode's calibration alone (``mode="coherent"``: the
   exact per-plane scale; ``calibrate="octaves"`` adds the octave gains), the coherent
   blend without and with calibration, and the paper's independent Laplacian levels
   (``mode="independent"``) against each exemplar, mean ± standard error over draws, with the
   coherent (default) − levels 1 difference and its standard error;
2. power per octave of the synthesis minus the exemplar's (dB, mean power over draws, summed
   over planes), per octave ``(2^-j-1, 2^-j]`` cycles per pixel: where the independent levels
   lose power and whether the coherent blend keeps it;
3. the same distance to a held-out realisation (a second seed, the other half of a photograph),
   so that a fit cannot score by copying its own exemplar;
4. synthesis cost at 1024² (warm: cached filter; cold: filter built) and model size.

Exemplars: a generated Gaussian field with long-range correlation (density ∝ (f² + f0²)^-1.5,
f0 = 1/64, colour-mixed), scikit-image's brick and gravel at 512², an exemplar with a 64-px
period (a 64² gravel crop tiled 8×8), grass (256² crop), the wood crop of ``coffee``, and a
128² colour crop of ``chelsea``'s fur. SAR, least squares, stabilize, default support.
"""
from __future__ import annotations

import argparse
import io
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _util import machine, table

from torchbtf import MultiscaleModel
from torchbtf.metrics import _periodic_component, power_spectrum_distance
from torchbtf.textures import builtin_texture

CONFIGS = [("levels 1", {"levels": 1, "mode": "independent"}),
           ("levels 1 calibrated", {"levels": 1, "mode": "coherent"}),
           ("levels 3 coherent uncalibrated", {"levels": 3, "mode": "coherent", "calibrate": False}),
           ("levels 3 independent (paper)", {"levels": 3, "mode": "independent"}),
           ("levels 3 coherent", {"levels": 3, "mode": "coherent"})]


def long_range_field(n: int = 256, seed: int = 0, f0: float = 1 / 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    fy = torch.fft.fftfreq(n, dtype=torch.float64)[:, None]
    fx = torch.fft.rfftfreq(n, dtype=torch.float64)[None]
    S = 1 / (fy ** 2 + fx ** 2 + f0 ** 2) ** 1.5
    z = torch.fft.irfft2(torch.fft.rfft2(torch.randn(3, n, n, generator=g, dtype=torch.float64)) * S.sqrt(), s=(n, n))
    z = z / z.std((-2, -1), keepdim=True)
    mix = torch.tensor([[0.6, 0.3, 0.1], [0.3, 0.6, 0.1], [0.2, 0.2, 0.6]], dtype=torch.float64)
    return (0.5 + 0.08 * torch.einsum("ij,jhw->ihw", mix, z))[None]


def exemplars(quick: bool) -> dict[str, torch.Tensor]:
    import skimage.data as sd

    def grey(a):
        return torch.from_numpy(a.astype(np.float64) / 255.0)[None, None]

    gravel = sd.gravel()
    out = {"long-range field 256²": long_range_field(128 if quick else 256)}
    if quick:
        out["brick 128²"] = grey(sd.brick()[:128, :128])
        return out
    out.update({
        "brick 512²": grey(sd.brick()),
        "gravel 512²": grey(gravel),
        "64-px period 512²": grey(np.tile(gravel[:64, :64], (8, 8))),
        "grass 256²": grey(sd.grass()[:256, :256]),
        "wood 390×110": builtin_texture(dtype=torch.float64),
        "chelsea fur 128²": torch.from_numpy(sd.chelsea()[200:328, 40:168].astype(np.float64).transpose(2, 0, 1)
                                             / 255.0)[None],
    })
    return out


def octave_power(x: torch.Tensor) -> np.ndarray:
    """Mean power per octave ``(hi/2, hi]``, hi = 1/2, 1/4, ... down to 2/min side, summed over planes.

    Of the periodic component (Moisan; what ``power_spectrum_distance`` uses by default): the
    jumps across a crop's borders would add a spurious cross of low-frequency power.
    """
    x = _periodic_component(x.double())
    x = x - x.mean((-2, -1), keepdim=True)
    H, W = x.shape[-2:]
    P = (torch.fft.fft2(x).abs() ** 2).sum(1).mean(0) / (H * W)
    f = torch.sqrt(torch.fft.fftfreq(H, dtype=torch.float64)[:, None] ** 2
                   + torch.fft.fftfreq(W, dtype=torch.float64)[None] ** 2)
    out, hi = [], 0.5
    while hi > 2.0 / min(H, W):
        m = (f > hi / 2) & (f <= hi)
        out.append(float(P[m].mean()))
        hi /= 2
    return np.array(out)


def holdout_pairs() -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """(training, held-out) pairs: two realisations, or two halves of one photograph."""
    import skimage.data as sd

    def grey(a):
        return torch.from_numpy(a.astype(np.float64) / 255.0)[None, None]

    wood = builtin_texture(dtype=torch.float64)
    cat = sd.chelsea().astype(np.float64).transpose(2, 0, 1) / 255.0
    out = {"long-range field 256², seeds 0 / 1": (long_range_field(256, 0), long_range_field(256, 1))}
    for name in ("brick", "gravel", "grass"):
        img = getattr(sd, name)()
        out[f"{name} 256×512, top / bottom half"] = (grey(img[:256]), grey(img[256:]))
    out["wood 195×110, top / bottom half"] = (wood[..., :195, :], wood[..., 195:, :])
    out["chelsea fur 128², two crops"] = (torch.from_numpy(cat[:, 200:328, 40:168])[None],
                                          torch.from_numpy(cat[:, 200:328, 168:296])[None])
    return out


def holdout(draws: int) -> str:
    """Spectrum distance to a held-out realisation: the fit may not copy its own exemplar."""
    rows = []
    for name, (train, test) in holdout_pairs().items():
        floor = float(power_spectrum_distance(train, test))
        cells, vals = [name, f"{floor:.3f}"], {}
        for label, cfg in CONFIGS:
            m = MultiscaleModel(factor="sar", stabilize=True, **cfg)
            p = m.fit(train)
            d = np.array([float(power_spectrum_distance(
                m.sample(p, tuple(test.shape[-2:]), generator=torch.Generator().manual_seed(s)).clamp(0, 1), test))
                for s in range(draws)])
            vals[label] = d
            cells.append(f"{d.mean():.3f} ± {d.std(ddof=1) / math.sqrt(draws):.3f}")
        diff = vals["levels 3 coherent"] - vals["levels 1"]
        cells.append(f"{diff.mean():+.3f} ± {diff.std(ddof=1) / math.sqrt(draws):.3f}")
        rows.append(cells)
    return table(rows, ["training / held out", "floor (the two)", *[c[0] for c in CONFIGS], "coherent − levels 1"])


def model_bytes(params) -> int:
    tensors, _ = params.to_state()
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: v.numpy() for k, v in tensors.items()})
    return buf.getbuffer().nbytes


def fidelity(texs: dict, draws: int) -> tuple[str, str, dict]:
    rows, orows, detail = [], [], {}
    for name, x in texs.items():
        size = tuple(x.shape[-2:])
        ex = octave_power(x)
        res = {}
        for label, cfg in CONFIGS:
            m = MultiscaleModel(factor="sar", stabilize=True, **cfg)
            p = m.fit(x)
            ys = [m.sample(p, size, generator=torch.Generator().manual_seed(s)) for s in range(draws)]
            d = np.array([float(power_spectrum_distance(y.clamp(0, 1), x)) for y in ys])
            pw = np.mean([octave_power(y) for y in ys], 0)
            # An octave without exemplar power (a periodic exemplar's lowest) is left out: nan.
            with np.errstate(divide="ignore", invalid="ignore"):
                res[label] = (d, np.where(ex > 0, 10 * np.log10(pw / ex), np.nan), getattr(p, "crossover", None))
        d1, dc = res["levels 1"][0], res["levels 3 coherent"][0]
        diff = dc - d1
        se = diff.std(ddof=1) / math.sqrt(draws)
        cx = res["levels 3 coherent"][2]
        cells = [name] + [f"{r[0].mean():.3f} ± {r[0].std(ddof=1) / math.sqrt(draws):.3f}" for r in res.values()]
        cells += [f"{diff.mean():+.3f} ± {se:.3f}", f"{float(cx[0]):.4g}"]
        rows.append(cells)
        for label, r in res.items():
            orows.append([name, label] + ["n/a" if np.isnan(v) else f"{v:+.1f}" for v in r[1]]
                         + [f"{np.nanmax(np.abs(r[1])):.1f}"])
        detail[name] = res
    t1 = table(rows, ["exemplar", *[c[0] for c in CONFIGS], "coherent − levels 1", "crossover"])
    n_oct = max(len(r) - 3 for r in orows)
    orows = [r[:-1] + [""] * (n_oct + 3 - len(r)) + r[-1:] for r in orows]
    head = ["exemplar", "config"] + [f"(1/{2 ** (j + 2)}, 1/{2 ** (j + 1)}]" for j in range(n_oct)] + ["max |Δ|"]
    return t1, table(orows, head), detail


def cost(size: int, repeats: int) -> str:
    """Warm and cold synthesis times, the configurations interleaved round by round (the
    machine is shared: interleaving exposes every configuration to the same load), medians."""
    x = builtin_texture(size=128)
    setups = []
    for label, cfg in [*CONFIGS, ("levels 3 coherent, crossover 1/4 (most work)",
                                  {"levels": 3, "mode": "coherent", "crossover": 0.25})]:
        m = MultiscaleModel(factor="sar", stabilize=True, synthesizer_options={"cache_size": 4}, **cfg)
        p = m.fit(x)
        c = getattr(p, "crossover", None)
        setups.append((label if c is None else f"{label} [chosen {float(c[0]):.4g}]", m, p,
                       torch.Generator().manual_seed(0)))
    warm = {s[0]: [] for s in setups}
    cold = {s[0]: [] for s in setups}
    for _, m, p, g in setups:
        m.sample(p, (size, size), generator=g)
    for r in range(repeats):
        for label, m, p, g in setups:
            t = time.perf_counter()
            m.sample(p, (size, size), generator=g)
            warm[label].append(time.perf_counter() - t)
            if r % 2 == 0:
                m.clear_cache()
                t = time.perf_counter()
                m.sample(p, (size, size), generator=g)
                cold[label].append(time.perf_counter() - t)
    base_w, base_c = statistics.median(warm[setups[0][0]]), statistics.median(cold[setups[0][0]])
    rows = []
    for label, m, p, _ in setups:
        tw, tc = statistics.median(warm[label]), statistics.median(cold[label])
        n = sum(q.coef.shape[1] + q.sigma2.shape[1] + q.mean.shape[1] for q in p.levels)
        n += 0 if getattr(p, "crossover", None) is None else 1
        n += 0 if getattr(p, "gains", None) is None else p.gains.shape[1]
        rows.append([label, f"{tw * 1e3:.1f}", f"{tw / base_w:.2f}×", f"{tc * 1e3:.1f}", f"{tc / base_c:.2f}×",
                     str(n), f"{model_bytes(p) / 1024:.1f}"])
    return table(rows, ["config", f"warm {size}² [ms]", "× levels 1", "cold [ms]", "× levels 1",
                        "parameters", "model [kB]"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--quick", action="store_true", help="tiny smoke setting")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    texs = exemplars(a.quick)
    t1, t2, _ = fidelity(texs, 2 if a.quick else a.draws)
    print(f"# Multiscale synthesis (`benchmarks/multiscale.py`)\n\n{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())},"
          f" {machine()}; {a.draws if not a.quick else 2} draws per exemplar, synthesized at the exemplar's size.\n")
    print("## Spectrum distance [dB] (mean ± standard error over draws)\n")
    print(t1)
    print("\n## Power per octave: synthesis − exemplar [dB]\n")
    print(t2)
    if not a.quick:
        print("\n## Held out: spectrum distance [dB] to another realisation (mean ± se over draws)\n")
        print("Fitted on the first, synthesized at the second's size and compared with the second; floor = "
              "the distance between the two themselves.\n")
        print(holdout(a.draws))
    size = 256 if a.quick else 1024
    print(f"\n## Cost at {size}² (wood fit at 128², 3 planes, float32; medians of interleaved runs; "
          "warm = cached filter, cold = filter built; model = compressed params)\n")
    print(cost(size, 3 if a.quick else 11))
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
