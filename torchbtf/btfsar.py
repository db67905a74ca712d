"""The BTF-SAR model end to end (paper section 2, MODEL.md "BTF-SAR model").

Fit: range map by photometric stereo, made seamless by the image roller; the illumination/view
space segmented into clusters (Lab cumulative histograms + K-means); the representative image of
each cluster decomposed by a Laplacian pyramid, one factor model (SAR by default) per level.

Synthesis for a query ``(theta_i, phi_i, theta_v, phi_v)``: the cluster of the nearest measured
direction pair (or a blend of the clusters of the nearest pairs, for directions never measured),
synthesized at any size, the pyramid collapsed, optionally bump-shaded with the range map.

What is stored: the range map tile (16-bit), per cluster and level the parameters, the
direction → cluster table and the measured angles. One ``.npz`` file with a format version and
JSON metadata, read with ``allow_pickle=False``.
"""
from __future__ import annotations

import io as _io
import json
import os
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .data import sampling
from .io import atomic_open
from .models.base import check_size
from .models.spectral import DEFAULT_NOISE, check_noise_kind
from .multiscale import MultiscaleModel, MultiscaleParams
from .support import Support

__all__ = ["BTFSAR", "FORMAT", "FORMAT_VERSION"]

FORMAT = "torchbtf-btfsar"
FORMAT_VERSION = 1


def _as_angles(*angles) -> tuple[torch.Tensor, bool]:
    parts = [torch.as_tensor(a, dtype=torch.float64) for a in angles]
    if any(p.dim() > 1 for p in parts):
        raise ValueError(f"angles must be floats or 1-D tensors, got shapes {[tuple(p.shape) for p in parts]}")
    scalar = all(p.dim() == 0 for p in parts)
    if any(p.numel() == 0 for p in parts):
        raise ValueError(f"angles must not be empty, got shapes {[tuple(p.shape) for p in parts]}")
    if not all(torch.isfinite(p).all() for p in parts):
        raise ValueError("angles must be finite")
    try:
        q = torch.stack(torch.broadcast_tensors(*[p.reshape(-1) for p in parts]), -1)
    except RuntimeError:
        raise ValueError(f"angle tensors do not broadcast: shapes {[tuple(p.shape) for p in parts]}") from None
    # Zenith angles beyond [0, 90] are below the surface (or a wrapped angle): refuse, not snap.
    for name, col in (("theta_i", 0), ("theta_v", 2)):
        t = q[:, col]
        if bool(((t < 0) | (t > 90)).any()):
            raise ValueError(f"{name} must be in [0, 90] degrees, got {float(t[(t < 0) | (t > 90)][0]):g}")
    return q, scalar


MAX_LEVELS = 16  # a 2^16-pixel pyramid: more levels in a file are corrupt
MAX_CHANNELS = 64


def _check_members(path) -> None:
    """Refuse a model file whose members would inflate beyond the budget, before inflating.

    Both the zip's declared sizes and the shapes in the ``.npy`` headers (numpy allocates from
    the header) are checked against :func:`torchbtf.limits.model_file_budget`.
    """
    from numpy.lib import format as npf

    from .limits import _fmt, model_file_budget

    budget = model_file_budget()
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        declared = sum(i.file_size for i in infos)
        if declared > budget:
            raise ValueError(f"{path}: members declare {_fmt(declared)} uncompressed, over the model-file budget "
                             f"of {_fmt(budget)} (TORCHBTF_MODEL_FILE_BUDGET)")
        for info in infos:
            with zf.open(info) as f:
                version = npf.read_magic(f)
                shape, _, dtype = (npf.read_array_header_1_0 if version == (1, 0) else npf.read_array_header_2_0)(f)
                need = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if need > info.file_size:
                    raise ValueError(f"{path}: member {info.filename} declares shape {shape} ({_fmt(need)}) but holds "
                                     f"only {_fmt(info.file_size)}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _check_meta(meta: dict, arrays: dict, path) -> None:
    """Types and ranges of the metadata, and the arrays' shapes, dtypes and values against them."""
    def bad(what: str):
        return ValueError(f"{path}: corrupt model metadata: {what}")

    for key in ("n_clusters", "levels", "factor", "estimator", "spectral", "bins", "roller", "periodic", "encoding",
                "channels", "fit_size", "height_scale", "support", "params"):
        if key not in meta:
            raise ValueError(f"{path}: corrupt or incomplete model file (metadata lacks {key!r})")
    K, levels, C = meta["n_clusters"], meta["levels"], meta["channels"]
    if not _is_int(K) or K < 1:
        raise bad(f"n_clusters must be a positive int, got {K!r}")
    if not _is_int(levels) or not 1 <= levels <= MAX_LEVELS:
        raise bad(f"levels must be an int in [1, {MAX_LEVELS}], got {levels!r}")
    if not _is_int(C) or not 1 <= C <= MAX_CHANNELS:
        raise bad(f"channels must be an int in [1, {MAX_CHANNELS}], got {C!r}")
    if not _is_int(meta["bins"]) or meta["bins"] < 1:
        raise bad(f"bins must be a positive int, got {meta['bins']!r}")
    for key in ("roller", "periodic"):
        if not isinstance(meta[key], bool):
            raise bad(f"{key} must be true or false, got {meta[key]!r}")
    if meta["encoding"] not in ("srgb", "linear"):
        raise bad(f"encoding must be 'srgb' or 'linear', got {meta['encoding']!r}")
    if meta["spectral"] not in (None, "3d", "pca2d"):
        raise bad(f"spectral must be null, '3d' or 'pca2d', got {meta['spectral']!r}")
    fs = meta["fit_size"]
    if not (isinstance(fs, list) and len(fs) == 2 and all(_is_int(v) and 1 <= v <= 2 ** 16 for v in fs)):
        raise bad(f"fit_size must be two ints in [1, 65536], got {fs!r}")
    hs = meta["height_scale"]
    if not (isinstance(hs, list) and len(hs) == 2 and all(_is_num(v) for v in hs) and hs[1] > 0):
        raise bad(f"height_scale must be [offset, scale > 0], two finite numbers, got {hs!r}")
    pm = meta["params"]
    if not (isinstance(pm, dict) and isinstance(pm.get("levels"), list) and len(pm["levels"]) == levels
            and all(isinstance(m, dict) for m in pm["levels"])):
        raise bad(f"params must describe {levels} levels")
    if "fit_info" in meta and not isinstance(meta["fit_info"], dict):
        raise bad("fit_info must be an object")

    # Arrays: dtype, shape and values, against the metadata.
    va, la, lab, rep, hc = (arrays[k] for k in ("view_angles", "light_angles", "labels", "representatives",
                                                 "height_codes"))
    for name, a in (("view_angles", va), ("light_angles", la)):
        if a.dtype.kind != "f" or a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != 2:
            raise ValueError(f"{path}: {name} must be a non-empty float (N, 2) array, got {a.dtype} {a.shape}")
        if not np.isfinite(a).all() or (a[:, 0] < 0).any() or (a[:, 0] > 90).any():
            raise ValueError(f"{path}: {name} must be finite with theta in [0, 90]")
    V, L = va.shape[0], la.shape[0]
    if K > V * L:
        raise bad(f"n_clusters={K} exceeds the {V * L} measured directions")
    if lab.dtype.kind not in "iu" or lab.shape != (V, L):
        raise ValueError(f"{path}: labels must be an int ({V}, {L}) array, got {lab.dtype} {lab.shape}")
    if lab.min() < 0 or lab.max() >= K:
        raise ValueError(f"{path}: labels must lie in [0, {K}), got [{lab.min()}, {lab.max()}]")
    if rep.dtype.kind not in "iu" or rep.shape != (K, 2):
        raise ValueError(f"{path}: representatives must be an int ({K}, 2) array, got {rep.dtype} {rep.shape}")
    if (rep < 0).any() or (rep[:, 0] >= V).any() or (rep[:, 1] >= L).any():
        raise ValueError(f"{path}: representatives index beyond the {V}x{L} measured directions")
    if hc.dtype != np.uint16 or hc.ndim != 2 or min(hc.shape) < 2:
        raise ValueError(f"{path}: height_codes must be a uint16 (h, w) array with h, w >= 2, got {hc.dtype} {hc.shape}")
    for k, a in arrays.items():
        if k.startswith("p:") and a.dtype not in (np.float32, np.float64):
            raise ValueError(f"{path}: parameter {k[2:]} must be float32 or float64, got {a.dtype}")
        if k.startswith("p:") and not np.isfinite(a).all():
            raise ValueError(f"{path}: parameter {k[2:]} contains NaN/Inf")


def _check_params(m: BTFSAR, path) -> None:
    """The parameters against the metadata: one level each, K clusters, C planes."""
    if len(m.params.levels) != m.levels:
        raise ValueError(f"{path}: {len(m.params.levels)} parameter levels, metadata says {m.levels}")
    for k, p in enumerate(m.params.levels):
        if p.model != m.factor:
            raise ValueError(f"{path}: level {k} holds {p.model} params, metadata says {m.factor}")
        if p.batch_size != m.n_clusters:
            raise ValueError(f"{path}: level {k} has {p.batch_size} parameter rows for {m.n_clusters} clusters")
        if p.channels != m.channels:
            raise ValueError(f"{path}: level {k} params have {p.channels} planes, metadata says {m.channels}")


class BTFSAR:
    """A fitted BTF-SAR material model.

    Parameters
    ----------
    n_clusters : int
        Clusters of the illumination/view space (paper: 20 suffice for most materials).
    levels : int
        Pyramid levels per cluster (3: chosen by ``benchmarks/multiscale.py``; see ``multiscale``).
    factor : {"sar", "car", "gmrf"}
        The factor model of every level.
    support : Support, optional
        The factor models' neighbourhood; default each model's own default (SAR: 10 one-sided
        offsets per plane pair, chosen from ``benchmarks/pareto.py``; CAR/GMRF: "3 neighbours").
    estimator : {"ls", "ml"}
        SAR estimation method (ignored by CAR/GMRF).
    spectral : {"3d", "pca2d"}, optional
        Multispectral model or KL-decorrelated 2D models; default the factor model's default.
    bins : int
        Cumulative-histogram thresholds per Lab channel for the segmentation.
    roller : bool
        Make the range map seamless with the image roller (else it is tiled as it is). Not
        needed, and not used, for ``periodic`` samples.
    periodic : bool, optional
        Integrate normals on the torus (True for toroidal samples such as the synthetic BTF) or
        with mirror borders (False, measured crops). Default: False.
    progress : bool
        Show a tqdm progress bar while fitting.
    multiscale : {"coherent", "independent"}, optional
        How the levels combine (:class:`torchbtf.MultiscaleModel` ``mode``): ``"coherent"``
        (default for SAR) blends Gaussian-pyramid SAR levels into one field;
        ``"independent"`` is the paper's independently synthesized Laplacian levels (the
        default, and the only choice, for CAR and GMRF).
    factor_options : dict, optional
        Further options of the factor estimator (e.g. ``{"stabilize": False}``).
    noise_kind : {"phase", "gaussian"}, optional
        The synthesizers' white noise (:func:`torchbtf.models.spectral.white_spectrum`):
        ``"phase"`` (default) random-phase noise, every synthesized image with its cluster
        model's power spectrum (and a grey plane's variance) exactly; ``"gaussian"`` the
        Gaussian field. Saved with the model (files saved before this option load with the
        default). Colour planes are matched to their expected power in every draw
        (:class:`~torchbtf.models.sar.SARSynthesizer` ``match_power``).

    Examples
    --------
    >>> from torchbtf.data import synthetic_btf, sampling
    >>> btf, _ = synthetic_btf(sampling=sampling.hemisphere([0, 45], [1, 4]), size=32, seed=0)  # doctest: +SKIP
    >>> model = BTFSAR(n_clusters=4, levels=2, progress=False).fit(btf)  # doctest: +SKIP
    >>> model.synthesize(30, 0, 0, 0, size=(64, 64)).shape  # doctest: +SKIP
    torch.Size([3, 64, 64])
    """

    def __init__(self, n_clusters: int = 20, levels: int = 3, factor: str = "sar", support: Support | None = None,
                 estimator: str = "ls", spectral: str | None = None, bins: int = 32, roller: bool = True,
                 periodic: bool = False, progress: bool = True, factor_options: dict | None = None,
                 multiscale: str | None = None, noise_kind: str = DEFAULT_NOISE):
        if not isinstance(n_clusters, int) or n_clusters < 1:
            raise ValueError(f"n_clusters must be a positive int, got {n_clusters!r}")
        if not isinstance(levels, int) or levels < 1:
            raise ValueError(f"levels must be a positive int, got {levels!r}")
        if factor not in ("sar", "car", "gmrf"):
            raise ValueError(f"factor must be 'sar', 'car' or 'gmrf', got {factor!r}")
        if estimator not in ("ls", "ml"):
            raise ValueError(f"estimator must be 'ls' or 'ml', got {estimator!r}")
        if multiscale is None:
            multiscale = "coherent" if factor == "sar" else "independent"
        if multiscale not in ("coherent", "independent") or (multiscale == "coherent" and factor != "sar"):
            raise ValueError(f"multiscale must be 'coherent' (SAR only) or 'independent', got {multiscale!r} "
                             f"with factor {factor!r}")
        self.multiscale = multiscale
        self.noise_kind = check_noise_kind(noise_kind)
        self.n_clusters, self.levels, self.factor = n_clusters, levels, factor
        self.support, self.estimator, self.spectral, self.bins = support, estimator, spectral, bins
        self.use_roller, self.periodic, self.progress = roller, periodic, progress
        self.factor_options = dict(factor_options or {})
        self.params: MultiscaleParams | None = None
        self.labels: torch.Tensor | None = None  # (V, L) cluster of each measured pair
        self.view_angles: torch.Tensor | None = None
        self.light_angles: torch.Tensor | None = None
        self.representatives: torch.Tensor | None = None  # (K, 2) [v, l]
        self.height_tile: torch.Tensor | None = None  # (h, w) seamless range-map tile, pixel units
        self.height_codes: torch.Tensor | None = None  # uint16 codes of the tile as stored
        self.height_scale: tuple[float, float] = (0.0, 1.0)
        self.encoding = "srgb"
        self.channels = 0
        self.fit_size: tuple[int, int] = (0, 0)
        self.fit_info: dict[str, Any] = {}
        self._multiscale: MultiscaleModel | None = None
        self._height_cache: dict = {}
        self.reset_counters()

    # ------------------------------------------------------------------ internals
    def _estimator_options(self) -> dict:
        opts = dict(self.factor_options)
        if self.support is not None:
            opts.setdefault("support", self.support)
        if self.factor == "sar":
            opts.setdefault("method", self.estimator)
            # Real representative images have near-unit-root residual levels: shrink, don't fail.
            opts.setdefault("stabilize", True)
            # A toroidal sample has no border jumps for the torus model to mistake for texture.
            opts.setdefault("periodize", not self.periodic)
        elif self.factor in ("car", "gmrf"):
            opts.setdefault("stabilize", True)
        if self.spectral is not None:
            opts.setdefault("spectral", self.spectral)
        return opts

    def _model(self) -> MultiscaleModel:
        if self._multiscale is None:
            syn = {"cache_size": 4 * self.n_clusters * 2} if self.factor == "sar" else {}
            syn["noise_kind"] = self.noise_kind
            self._multiscale = MultiscaleModel(self.levels, self.factor, syn, mode=self.multiscale,
                                               **self._estimator_options())
        return self._multiscale

    def _check_fitted(self) -> None:
        if self.params is None:
            raise RuntimeError("the model is not fitted: call fit(btf) or BTFSAR.load(path)")

    @property
    def device(self) -> torch.device:
        """Device of the parameters (CPU until moved with :meth:`to`)."""
        self._check_fitted()
        return self.params.levels[0].device

    def to(self, device) -> BTFSAR:
        """Move the parameters (and cached state) to ``device``; returns ``self``."""
        self._check_fitted()
        self.params = self.params.to(device)
        self._multiscale = None  # filters are cached per device: rebuild lazily
        return self

    def reset_counters(self) -> None:
        """Clear the record of what was synthesized (see :attr:`counters`)."""
        self.counters: dict[str, Any] = {"clusters_synthesized": set(), "calls": 0}

    # ------------------------------------------------------------------ fit
    def fit(self, btf, generator: torch.Generator | None = None) -> BTFSAR:
        """Fit the model to a BTF (``torchbtf.BTF``); returns ``self``."""
        from tqdm.auto import tqdm

        from . import rangemap
        from .roller import Roller
        from .segment import segment

        for attr in ("view_angles", "light_angles", "get", "batches", "shape"):
            if not hasattr(btf, attr):
                raise TypeError(f"fit needs a torchbtf.BTF (missing .{attr}), got {type(btf).__name__}")
        V, L, C, H, W = btf.shape
        if V * L < self.n_clusters:
            raise ValueError(f"n_clusters={self.n_clusters} exceeds the {V * L} measured images")
        if min(H, W) < 2 ** (self.levels - 1) * 8:
            raise ValueError(f"images {H}x{W} are too small for {self.levels} pyramid levels "
                             f"(need at least {2 ** (self.levels - 1) * 8} pixels per side)")
        times: dict[str, float] = {}
        bar = tqdm(total=4, desc="BTF-SAR fit", disable=not self.progress, leave=False)
        t0 = time.perf_counter()
        bar.set_postfix_str("range map")
        rm = rangemap.estimate(btf, periodic=self.periodic)
        height = rm.height.to(torch.float32)
        if self.use_roller and not self.periodic:
            roll = Roller().fit(height[None])
            tile = roll.tile(tuple(roll.box[2:]))[0]
        else:  # a toroidal sample's range map is seamless as it is
            tile = height
        self._set_height(tile)
        times["range_map"] = time.perf_counter() - t0
        bar.update()

        t0 = time.perf_counter()
        bar.set_postfix_str("segmentation")
        seg = segment(btf, n_clusters=self.n_clusters, bins=self.bins, generator=generator)
        times["segmentation"] = time.perf_counter() - t0
        bar.update()

        t0 = time.perf_counter()
        bar.set_postfix_str("factor models")
        reps = seg.representatives
        images = torch.stack([btf.get(int(v), int(l), linear=False) for v, l in reps.tolist()])
        self.params = self._model().fit(images.to(torch.float32))
        times["factor_models"] = time.perf_counter() - t0
        bar.update()

        self.labels = seg.labels.to(torch.int64).cpu()
        self.representatives = reps.cpu()
        self.view_angles = btf.view_angles.to(torch.float64).cpu()
        self.light_angles = btf.light_angles.to(torch.float64).cpu()
        self.encoding = getattr(btf, "encoding", "srgb")
        self.channels = C
        self.fit_size = (H, W)
        self.n_clusters = int(seg.n_clusters)
        bar.update()
        bar.close()
        self.fit_info = {"times": times, "range_map_view": int(rm.view)}
        return self

    def _set_height(self, tile: torch.Tensor) -> None:
        """Quantize the range-map tile to 16 bits (what is stored) and keep its exact decoding."""
        lo, hi = float(tile.min()), float(tile.max())
        scale = (hi - lo) / 65535.0 if hi > lo else 1.0
        codes = torch.round((tile.double() - lo) / scale).clamp(0, 65535).to(torch.int32)
        self._set_codes(codes, lo, scale)

    def _set_codes(self, codes: torch.Tensor, lo: float, scale: float) -> None:
        self.height_codes = codes
        self.height_scale = (lo, scale)
        h = codes.to(torch.float64) * scale + lo
        self.height_tile = (h - h.mean()).to(torch.float32)
        self._height_cache = {}

    # ------------------------------------------------------------------ queries
    def height_map(self, size=None) -> torch.Tensor:
        """Range map ``(H, W)`` in pixel units, tiled seamlessly to ``size`` (default: as fitted)."""
        self._check_fitted()
        tile = self.height_tile
        if size is None:
            return tile.clone()
        h, w = check_size(size)
        rows = torch.arange(h) % tile.shape[0]
        cols = torch.arange(w) % tile.shape[1]
        return tile[rows[:, None], cols[None, :]]

    def normal_map(self, size=None) -> torch.Tensor:
        """Unit normals ``(3, H, W)`` of :meth:`height_map` (CONVENTIONS.md frame, periodic)."""
        from .rangemap import height_to_normals

        key = None if size is None else check_size(size)
        if key not in self._height_cache:
            self._height_cache[key] = height_to_normals(self.height_map(size), periodic=True).to(torch.float32)
        return self._height_cache[key]

    def nearest_pairs(self, theta_i, phi_i, theta_v, phi_v) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices ``(v, l)`` ``(N,)`` of the nearest measured view and light (angular distance)."""
        self._check_fitted()
        q, _ = _as_angles(theta_i, phi_i, theta_v, phi_v)
        l = sampling.nearest_direction(q[:, :2], self.light_angles)
        v = sampling.nearest_direction(q[:, 2:], self.view_angles)
        return v, l

    def cluster_of(self, theta_i, phi_i, theta_v, phi_v) -> torch.Tensor:
        """Cluster id ``(N,)`` of the nearest measured direction pair of each query."""
        v, l = self.nearest_pairs(theta_i, phi_i, theta_v, phi_v)
        return self.labels[v, l]

    def blend_weights(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, k: int = 4
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clusters and weights for an unmeasured direction: the ``k`` nearest measured pairs.

        Distance of a pair = angle between the query and measured light + angle between the
        views (degrees); weights ∝ 1 / distance (an exact match gets weight 1), summed per
        cluster. Returns ``(clusters (M,), weights (M,))`` with weights summing to 1.
        """
        self._check_fitted()
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        q, _ = _as_angles(theta_i, phi_i, theta_v, phi_v)
        if q.shape[0] != 1:
            raise ValueError("blend_weights takes one direction pair")
        dl = sampling.angular_distance(q[:, :2], self.light_angles)  # (L,)
        dv = sampling.angular_distance(q[:, 2:], self.view_angles)  # (V,)
        d = (dv[:, None] + dl[None, :]).flatten()
        k = min(k, d.numel())
        dist, idx = torch.topk(d, k, largest=False)
        labels = self.labels.flatten()[idx]
        if float(dist[0]) < 1e-9:
            return labels[:1], torch.ones(1, dtype=torch.float64)
        w = 1.0 / dist
        clusters = torch.unique(labels)
        weights = torch.stack([w[labels == c].sum() for c in clusters])
        return clusters, weights / weights.sum()

    def cluster_weights(self, theta_i, phi_i, theta_v, phi_v, k: int = 4) -> torch.Tensor:
        """Blend weights over all clusters for a batch of direction pairs, continuous in them.

        Like :meth:`blend_weights` (the ``k`` nearest measured pairs, distance = light angle +
        view angle), but pair ``j`` weighs ``1/d_j − 1/d_{k+1}``: the pair about to leave the
        ``k`` nearest has weight 0, so the weights never jump as the query moves. Rendering
        needs that to blend the clusters across a curved surface without seams.

        Shape:
            angles ``(N,)`` each → ``(N, n_clusters)`` float64, rows summing to 1.

        Examples
        --------
        >>> w = model.cluster_weights([30.0, 31.0], [0.0, 5.0], [0.0, 0.0], [0.0, 0.0])  # doctest: +SKIP
        >>> w.shape, w.sum(1)  # doctest: +SKIP
        (torch.Size([2, 20]), tensor([1., 1.], dtype=torch.float64))
        """
        self._check_fitted()
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be a positive int, got {k!r}")
        q, _ = _as_angles(theta_i, phi_i, theta_v, phi_v)
        labels = self.labels.flatten().cpu()
        light, view = self.light_angles.cpu(), self.view_angles.cpu()
        n, pairs, n_l = q.shape[0], labels.numel(), light.shape[0]
        kk = min(k + 1, pairs)
        out = torch.zeros(n, self.n_clusters, dtype=torch.float64)
        step = max(1, (1 << 22) // (light.shape[0] + view.shape[0]))  # bounded memory
        lvec, vvec = sampling.to_vectors(light.double()), sampling.to_vectors(view.double())

        def degrees(a, b):  # great-circle angle from the chord: exact for small angles too
            chord = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
            return torch.rad2deg(2 * torch.asin((chord / 2).clamp(max=1.0)))

        for s in range(0, n, step):
            qc = q[s : s + step]
            dl = degrees(sampling.to_vectors(qc[:, :2]), lvec)  # (n, L)
            dv = degrees(sampling.to_vectors(qc[:, 2:]), vvec)  # (n, V)
            # the kk smallest sums dv + dl use only the kk smallest dv and the kk smallest dl
            dvs, iv = torch.topk(dv, min(kk, dv.shape[1]), dim=1, largest=False)
            dls, il = torch.topk(dl, min(kk, n_l), dim=1, largest=False)
            dist, j = torch.topk((dvs[:, :, None] + dls[:, None, :]).flatten(1), kk, dim=1, largest=False)
            idx = iv.gather(1, j // dls.shape[1]) * n_l + il.gather(1, j % dls.shape[1])
            inv = 1.0 / dist.clamp_min(1e-9)
            w = inv[:, :k] - inv[:, k:] if kk > k else inv
            lab = labels[idx[:, : w.shape[1]]]
            block = torch.zeros(qc.shape[0], self.n_clusters, dtype=torch.float64).scatter_add_(1, lab, w)
            # exact matches and ties at the k-th distance (all weights 0): the nearest pair alone
            alone = (dist[:, 0] < 1e-9) | (block.sum(1) <= 0)
            if alone.any():
                block[alone] = 0.0
                block[alone, labels[idx[alone, 0]]] = 1.0
            out[s : s + step] = block / block.sum(1, keepdim=True)
        return out

    # ------------------------------------------------------------------ synthesis
    def request_bytes(self, size, n: int = 1, filters: int = 1) -> int:
        """Estimated peak bytes of synthesizing ``n`` textures of ``size`` (see :mod:`torchbtf.limits`).

        Per pixel of all pyramid levels (4/3 of the finest): ``filters`` spectral filters of
        C×C complex half-spectra, the noise, spectrum, field, collapse and shading buffers
        (about 8 C values); measured at 120–220 B/px for C = 3 in float32.
        """
        self._check_fitted()
        h, w = check_size(size)
        es = self.params.levels[0].dtype.itemsize
        C = max(self.channels, self.params.levels[0].channels)
        px = 4 / 3 * h * w
        return int(px * es * (3 * C * C * filters + 8 * C) + n * C * h * w * 4)

    def _check_budget(self, size, n: int = 1, filters: int = 1) -> None:
        from .limits import check_memory

        h, w = size
        check_memory(self.request_bytes(size, n, filters), f"synthesis of {n} x {h}x{w}")

    def synthesize_cluster(self, k: int, size=None, generator: torch.Generator | None = None,
                           skip_levels: int = 0) -> torch.Tensor:
        """The smooth texture of cluster ``k``: ``(C, H, W)`` float32, encoded like the BTF, in [0, 1].

        ``skip_levels=j`` drops the ``j`` finest levels: ``(ceil(H / 2^j), ceil(W / 2^j))``.
        Only this cluster's params are used; the spectral filters are cached per (cluster, size).
        """
        self._check_fitted()
        if not isinstance(k, (int, np.integer)) or not 0 <= int(k) < self.n_clusters:
            raise ValueError(f"cluster index must be an int in [0, {self.n_clusters}), got {k!r}")
        size = check_size(size if size is not None else self.fit_size)
        self._check_budget(size)
        out = self._model().sample(self.params.select(int(k)), size, generator, skip_levels)[0]
        self.counters["clusters_synthesized"].add((int(k), size, int(skip_levels)))
        self.counters["calls"] += 1
        return out.clamp_(0, 1)  # in place: ``out`` is this call's own fresh tensor

    def synthesize(self, theta_i, phi_i, theta_v, phi_v, size=None, generator: torch.Generator | None = None,
                   shading: str = "none", interpolation: str = "nearest") -> torch.Tensor:
        """Synthesize the material for an illumination/view direction pair (degrees).

        Parameters
        ----------
        theta_i, phi_i, theta_v, phi_v : float or 1-D tensors
            Light and view directions; tensors give a batch of queries.
        size : (H, W), optional
            Output size (any; default the fitted size).
        generator : torch.Generator, optional
        shading : {"none", "bump"}
            ``"bump"``: modulate by the range map's normals under the light (relative Lambert,
            :func:`torchbtf.render.bump.bump_shade`).
        interpolation : {"nearest", "blend"}
            ``"nearest"``: the cluster of the nearest measured pair. ``"blend"``: a weighted sum
            of the textures of the clusters of the 4 nearest measured pairs, all drawn with the
            same noise (so they align), weights from :meth:`blend_weights`: for directions
            never measured.

        Returns
        -------
        Tensor ``(C, H, W)``, or ``(N, C, H, W)`` for tensor angles; float32 in [0, 1].
        """
        self._check_fitted()
        if shading not in ("none", "bump"):
            raise ValueError(f"shading must be 'none' or 'bump', got {shading!r}")
        if interpolation not in ("nearest", "blend"):
            raise ValueError(f"interpolation must be 'nearest' or 'blend', got {interpolation!r}")
        q, scalar = _as_angles(theta_i, phi_i, theta_v, phi_v)
        size = check_size(size if size is not None else self.fit_size)
        self._check_budget(size, q.shape[0], filters=4 if interpolation == "blend" else 1)
        outs = []
        for ti, pi, tv, pv in q.tolist():
            if interpolation == "nearest":
                tex = self.synthesize_cluster(int(self.cluster_of(ti, pi, tv, pv)[0]), size, generator)
            else:
                clusters, weights = self.blend_weights(ti, pi, tv, pv)
                # Every cluster is drawn with the same noise (same generator state), on the
                # generator's device (the model's when none is given).
                gdev = generator.device if generator is not None else self.device
                state = generator.get_state() if generator is not None else None
                seed = None if generator is not None else int(torch.randint(0, 2 ** 62, (1,)))
                tex = 0
                for c, w in zip(clusters.tolist(), weights.tolist()):
                    g = torch.Generator(device=gdev)
                    if state is not None:
                        g.set_state(state)
                    else:
                        g.manual_seed(seed)
                    tex = tex + w * self.synthesize_cluster(c, size, g)
                if generator is not None:  # advance the caller's generator past that one draw
                    generator.set_state(g.get_state())
            if shading == "bump":
                from .render.bump import bump_shade

                light = sampling.to_vectors(torch.tensor([[ti, pi]], dtype=torch.float64))[0].to(tex.dtype)
                tex = bump_shade(tex, self.normal_map(size), light, relative=True, encoding=self.encoding)
            outs.append(tex)
        return outs[0] if scalar else torch.stack(outs)

    # ------------------------------------------------------------------ persistence
    def _arrays(self) -> dict[str, np.ndarray]:
        self._check_fitted()
        tensors, pmeta = self.params.to_state()
        meta = {
            "format": FORMAT, "version": FORMAT_VERSION, "n_clusters": self.n_clusters, "levels": self.levels,
            "multiscale": self.multiscale, "noise_kind": self.noise_kind,
            "factor": self.factor, "estimator": self.estimator, "spectral": self.spectral, "bins": self.bins,
            "roller": self.use_roller, "periodic": self.periodic, "encoding": self.encoding,
            "channels": self.channels, "fit_size": list(self.fit_size), "height_scale": list(self.height_scale),
            "support": None if self.support is None else self.support.to_dict(), "params": pmeta,
            "fit_info": self.fit_info,
        }
        arrays = {f"p:{k}": v.numpy() for k, v in tensors.items()}
        K = self.n_clusters
        arrays.update({
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            "labels": self.labels.numpy().astype(np.uint8 if K <= 256 else np.int32),
            "representatives": self.representatives.numpy().astype(np.int32),
            "view_angles": self.view_angles.numpy().astype(np.float32),
            "light_angles": self.light_angles.numpy().astype(np.float32),
            "height_codes": self.height_codes.numpy().astype(np.uint16),
        })
        return arrays

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to one compact ``.npz`` file, atomically (temp file + rename)."""
        path = Path(path)
        arrays = self._arrays()
        with atomic_open(path) as f:
            np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> BTFSAR:
        """Read a model written by :meth:`save` (no pickle). Clear errors for bad files."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no model file at {path}")
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as fh:
                head = fh.read(4)
            why = "corrupt or truncated zip archive" if head == b"PK\x03\x04" else "not an .npz/zip archive"
            raise ValueError(f"{path} is not a readable torchbtf model file ({why})")
        try:
            _check_members(path)
            # Our own handle: np.load leaks its file when the zip directory is unreadable.
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError) as e:
            raise ValueError(f"{path} is not a readable torchbtf model file (corrupt or truncated): {e}") from e
        if "meta" not in arrays:
            raise ValueError(f"{path} is not a torchbtf model file (no metadata)")
        try:
            meta = json.loads(arrays["meta"].tobytes().decode())
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
            raise ValueError(f"{path}: corrupt model metadata: {type(e).__name__}: {str(e)[:200]}") from None
        if not isinstance(meta, dict):
            raise ValueError(f"{path}: corrupt model metadata (not a JSON object)")  # noqa: TRY004 (a corrupt file, not a caller type error)
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} file (format {meta.get('format')!r})")
        if meta.get("version") != FORMAT_VERSION:
            raise ValueError(f"{path} has format version {meta.get('version')!r}; this torchbtf reads version "
                             f"{FORMAT_VERSION}")
        try:
            return cls._from_arrays(arrays, meta, path)
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"{path}: corrupt or incomplete model file ({type(e).__name__}: {e})") from e

    @classmethod
    def _from_arrays(cls, arrays: dict, meta: dict, path) -> BTFSAR:
        missing = [k for k in ("labels", "representatives", "view_angles", "light_angles", "height_codes") if k not in arrays]
        if missing:
            raise ValueError(f"{path} is missing {missing}")
        _check_meta(meta, arrays, path)
        support = None if meta["support"] is None else Support.from_dict(meta["support"])
        m = cls(n_clusters=meta["n_clusters"], levels=meta["levels"], factor=meta["factor"], support=support,
                estimator=meta["estimator"], spectral=meta["spectral"], bins=meta["bins"], roller=meta["roller"],
                periodic=meta["periodic"], progress=False,
                multiscale=meta.get("multiscale", "independent"),  # files before it: the paper's levels
                noise_kind=meta.get("noise_kind", DEFAULT_NOISE))
        tensors = {k[2:]: torch.from_numpy(v.copy()) for k, v in arrays.items() if k.startswith("p:")}
        try:
            m.params = MultiscaleParams.from_state(tensors, meta["params"])
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f"{path}: corrupt model parameters: {e}") from e
        m.labels = torch.from_numpy(arrays["labels"].astype(np.int64))
        m.representatives = torch.from_numpy(arrays["representatives"].astype(np.int64))
        m.view_angles = torch.from_numpy(arrays["view_angles"].astype(np.float64))
        m.light_angles = torch.from_numpy(arrays["light_angles"].astype(np.float64))
        lo, scale = meta["height_scale"]
        m._set_codes(torch.from_numpy(arrays["height_codes"].astype(np.int32)), lo, scale)
        m.encoding, m.channels = meta["encoding"], meta["channels"]
        m.fit_size = tuple(meta["fit_size"])
        m.fit_info = meta.get("fit_info", {})
        if m.labels.shape != (m.view_angles.shape[0], m.light_angles.shape[0]):
            raise ValueError(f"{path}: direction table {tuple(m.labels.shape)} does not match the angles")
        _check_params(m, path)
        return m

    def nbytes(self) -> int:
        """Bytes of the model file as :meth:`save` writes it."""
        buf = _io.BytesIO()
        np.savez_compressed(buf, **self._arrays())
        return buf.getbuffer().nbytes

    def compression_ratio(self, btf, path: str | os.PathLike | None = None) -> float:
        """Bytes of the measured BTF as stored ÷ bytes of the model file (``path``, or as saved)."""
        size = Path(path).stat().st_size if path is not None else self.nbytes()
        return btf.nbytes_stored / size

    def __repr__(self) -> str:
        state = "unfitted" if self.params is None else f"fitted on {self.labels.shape[0]}x{self.labels.shape[1]} directions"
        return (f"BTFSAR(n_clusters={self.n_clusters}, levels={self.levels}, multiscale={self.multiscale!r}, "
                f"factor={self.factor!r}, "
                f"estimator={self.estimator!r}, {state})")
