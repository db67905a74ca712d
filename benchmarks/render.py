"""Rendering benchmark: displaced-grid render, orbiting-light frame rate, and what skipping saves.

Measures

1. one 512×512 render of a 256² grid displaced by the range map (cold cache: plan + synthesis +
   GL), and the same frame again with the cache warm;
2. frames per second of a light circling the object with the cache warm;
3. the synthesis time of the clusters the scene needs (at the planned pyramid level) against
   synthesizing every cluster at full resolution, i.e. the time the skipping saves.

Uses a real :class:`torchbtf.BTFSAR` fitted on a small synthetic BTF when available, otherwise
(or with ``--stand-in``) a stand-in model with FFT-filtered noise textures (reported as such).

Run: ``python benchmarks/render.py [--size 512 --grid 256 --frames 16 --json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import torch

from torchbtf.render import (
    Camera,
    Light,
    Scene,
    SceneObject,
    SceneRenderer,
    angles_to_vectors,
    orbit_lights,
)
from torchbtf.render.bump import height_to_normals
from torchbtf.render.io import atomic_path
from torchbtf.render.planner import cluster_generator


class StandInModel:
    """20 clusters: 5 light polar bins × 4 azimuth quadrants; FFT-filtered noise textures."""

    levels = 3
    channels = 3
    n_clusters = 20

    def __init__(self, fitted: int = 64) -> None:
        self.fitted = fitted
        g = torch.Generator().manual_seed(0)
        h = torch.randn(fitted, fitted, generator=g)
        spec = torch.fft.rfft2(h)
        fy = torch.fft.fftfreq(fitted).abs().view(-1, 1)
        fx = torch.fft.rfftfreq(fitted).view(1, -1)
        self._height = torch.fft.irfft2(spec / (1 + 1500 * (fx**2 + fy**2)), s=(fitted, fitted)) * 40
        self.counters = {"clusters_synthesized": set()}

    def cluster_of(self, theta_i, phi_i, theta_v, phi_v):
        ti = torch.as_tensor(theta_i, dtype=torch.float64).reshape(-1)
        pi = torch.as_tensor(phi_i, dtype=torch.float64).reshape(-1)
        return (ti // 18).clamp(0, 4).long() * 4 + ((pi % 360) // 90).clamp(0, 3).long()

    def height_map(self, size=None):
        if size is None:
            return self._height.clone()
        reps = (math.ceil(size[0] / self.fitted), math.ceil(size[1] / self.fitted))
        return self._height.repeat(*reps)[: size[0], : size[1]].contiguous()

    def normal_map(self, size=None):
        return height_to_normals(self.height_map(size))

    def synthesize_cluster(self, k, size, generator=None, skip_levels=0):
        h, w = (math.ceil(s / 2**skip_levels) for s in size)
        self.counters["clusters_synthesized"].add((int(k), tuple(size), int(skip_levels)))
        noise = torch.randn(3, h, w, generator=generator)
        fy = torch.fft.fftfreq(h).abs().view(-1, 1)
        fx = torch.fft.rfftfreq(w).view(1, -1)
        field = torch.fft.irfft2(torch.fft.rfft2(noise) / (1 + 400 * (fx**2 + fy**2)), s=(h, w))
        return (0.25 + 0.5 * k / 19 + 0.5 * field).clamp(0, 1)


def _real_model(size: int):
    import torchbtf
    from torchbtf.data import synthetic_btf
    from torchbtf.data.sampling import ubo81

    btf, _ = synthetic_btf(ubo81()[::3], size=size, seed=0)
    model = torchbtf.BTFSAR(n_clusters=8, levels=2, periodic=True, progress=False)
    t = time.perf_counter()
    model.fit(btf)
    return model, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512, help="image side in pixels")
    ap.add_argument("--grid", type=int, default=256, help="grid vertices per side")
    ap.add_argument("--texture", type=int, default=256, help="texture / range-map side in texels")
    ap.add_argument("--frames", type=int, default=16, help="frames of the orbiting light")
    ap.add_argument("--stand-in", action="store_true", help="use the stand-in model even if BTFSAR exists")
    ap.add_argument("--fit-size", type=int, default=32, help="synthetic BTF size for the real model")
    ap.add_argument("--backend", default=None, help="osmesa or egl (default: automatic)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args()

    fit_s = None
    kind = "stand-in"
    model = None
    if not args.stand_in:
        try:
            model, fit_s = _real_model(args.fit_size)
            kind = f"BTFSAR fitted on a {args.fit_size}² synthetic BTF"
        except (ImportError, AttributeError, RuntimeError, ValueError) as exc:
            print(f"(BTFSAR not usable here: {type(exc).__name__}: {exc}; using the stand-in model)")
    if model is None:
        model = StandInModel()

    light = Light(direction=tuple(angles_to_vectors(45.0, 30.0).tolist()))
    scene = Scene(
        objects=[
            SceneObject(model=model, size=(args.texture, args.texture), grid=args.grid, height_scale=2.0)
        ],
        lights=[light],
        camera=Camera(position=(0.0, -1.0, 1.1), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), yfov=45.0),
        width=args.size,
        height=args.size,
        footprint_quantile=0.05,
    )
    res: dict = {
        "model": kind,
        "fit_s": fit_s,
        "machine": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "image": args.size,
        "grid": args.grid,
        "texture": args.texture,
    }
    with SceneRenderer(scene, backend=args.backend) as r:
        res["backend"] = r.backend
        r._gl()  # GL start-up is not part of a frame
        t = time.perf_counter()
        cold = r.render()
        res["cold_frame_s"] = time.perf_counter() - t
        res["cold_times"] = cold.log.times
        res["clusters_needed"] = len(cold.log.clusters_computed)
        res["clusters_total"] = int(model.n_clusters)
        res["skip_levels"] = cold.log.skip_levels["object0"]
        t = time.perf_counter()
        warm = r.render()
        res["warm_frame_s"] = time.perf_counter() - t
        res["warm_times"] = warm.log.times

        # circling light: one lap warms the cache, the second is timed
        lights = [orbit_lights([light], 360.0 * f / args.frames)[0] for f in range(args.frames)]
        t = time.perf_counter()
        computed = sum(len(r.render(lights=[lt]).log.clusters_computed) for lt in lights)
        res["orbit_first_lap_s"] = time.perf_counter() - t
        res["orbit_first_lap_computed"] = computed
        t = time.perf_counter()
        for lt in lights:
            r.render(lights=[lt])
        res["orbit_warm_fps"] = args.frames / (time.perf_counter() - t)

    # skipping: synthesize what a frame needs vs every cluster at full resolution, for this view
    # and for the same object seen small (camera 8x farther: coarser pyramid levels)
    size = (args.texture, args.texture)
    far_cam = Camera(position=(0.0, -8.0, 8.8), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), yfov=45.0)
    with SceneRenderer(scene, backend=args.backend) as r:
        far = r.render(camera=far_cam)
        # a light near the zenith over a shallow relief seen from above: few clusters occur
        top = r.render(lights=[Light(direction=(0.1, 0.0, 1.0))], camera=Camera(position=(0.0, 0.0, 2.0)))
    res["top_clusters_needed"] = len(top.log.clusters_computed)
    res["top_skip_levels"] = top.log.skip_levels["object0"]
    res["far_skip_levels"] = far.log.skip_levels["object0"]
    res["far_clusters_needed"] = len(far.log.clusters_computed)

    def synth(entries) -> float:
        t = time.perf_counter()
        for k, j in entries:
            model.synthesize_cluster(k, size=size, generator=cluster_generator(0, k), skip_levels=j)
        return time.perf_counter() - t

    # models cache their spectral filters per (cluster, size): build them all first, so both
    # sides of the comparison time synthesis work only
    levels_used = {0, res["skip_levels"], res["far_skip_levels"], res["top_skip_levels"]}
    synth([(k, j) for k in range(model.n_clusters) for j in levels_used])
    res["synth_all_s"] = synth([(k, 0) for k in range(model.n_clusters)])
    res["synth_needed_s"] = synth([(e["cluster"], e["skip_levels"]) for e in cold.log.clusters_computed])
    res["far_synth_needed_s"] = synth([(e["cluster"], e["skip_levels"]) for e in far.log.clusters_computed])
    res["top_synth_needed_s"] = synth([(e["cluster"], e["skip_levels"]) for e in top.log.clusters_computed])

    print(f"render benchmark ({res['model']}, backend {res['backend']}, {res['threads']} threads)")
    print(f"  {args.size}x{args.size} render of a displaced {args.grid}^2 grid, {args.texture}^2 texture")
    print(
        f"    cold cache: {res['cold_frame_s']:.3f} s  (plan {cold.log.times['plan']:.3f}, "
        f"synthesis {cold.log.times['synthesize']:.3f}, GL {cold.log.times['render']:.3f})"
    )
    print(f"    warm cache: {res['warm_frame_s']:.3f} s")
    print(
        f"  circling light, {args.frames} frames: first lap {res['orbit_first_lap_s']:.2f} s "
        f"({computed} new clusters), warm {res['orbit_warm_fps']:.2f} frames/s"
    )
    print(f"  skipping, synthesis of every cluster at full size: {res['synth_all_s']:.3f} s")
    print(
        f"    this view: {res['clusters_needed']}/{res['clusters_total']} clusters at skip_levels "
        f"{res['skip_levels']}: {res['synth_needed_s']:.3f} s "
        f"(saved {res['synth_all_s'] - res['synth_needed_s']:.3f} s)"
    )
    print(
        f"    object 8x farther: {res['far_clusters_needed']}/{res['clusters_total']} clusters at "
        f"skip_levels {res['far_skip_levels']}: {res['far_synth_needed_s']:.3f} s "
        f"(saved {res['synth_all_s'] - res['far_synth_needed_s']:.3f} s)"
    )
    print(
        f"    seen from above, light near the zenith: {res['top_clusters_needed']}/{res['clusters_total']} "
        f"clusters at skip_levels {res['top_skip_levels']}: {res['top_synth_needed_s']:.3f} s "
        f"(saved {res['synth_all_s'] - res['top_synth_needed_s']:.3f} s)"
    )
    if args.json:
        with atomic_path(args.json) as tmp, open(tmp, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
