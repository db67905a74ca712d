"""An endless, reproducible stream of synthetic textures for training networks.

:class:`TextureStream` is a :class:`torch.utils.data.IterableDataset` of samples drawn from
one or many fitted models: whole material models (BTF-SAR-like: ``synthesize`` and
``cluster_of``) and/or plain factor-model params (SAR, CAR, GMRF). Sample ``i`` is a pure
function of ``(base_seed, i)``: a 64-bit seed pair is derived from both with
:class:`numpy.random.SeedSequence`, the first seeds a CPU generator that picks the model, the
params entry or direction pair, the second seeds the generator that draws the texture. So a
sample never depends on the number of DataLoader workers, the batch size, the rank or the
world size, and a run can be resumed or audited sample by sample (:meth:`TextureStream.sample`).

The global index sequence ``0, 1, 2, …`` is split first by rank (``i ≡ rank mod world_size``),
then within the rank by DataLoader worker, interleaved, so that the union over all ranks and
workers is exactly the sequence, each index once.

Synthesis reuses one synthesizer per model, whose filter cache holds every params entry (for
SAR: after the first sample of an entry a draw is the noise, drawn directly in the DFT
domain, the triangular Cholesky factor of the entry's cross-spectral density applied in place,
and one inverse FFT: ``SARSynthesizer(draw="cholesky", match_power=False)``, random-phase noise
whose expected spectrum is exact per frequency, each draw's colour planes not rescaled; a whole
material model's samples are its own ``synthesize``, with that model's noise options). Samples
are drawn one at a time: at
256² a batched FFT of several samples was measured slower per sample than single ones on the
development CPU (the batch no longer fits the cache), and per-sample generators keep the
content independent of batching.
"""
from __future__ import annotations

import inspect
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import IterableDataset, get_worker_info

from ..models.base import _REGISTRY, FactorParams, check_size

__all__ = ["TextureStream", "sample_seeds", "shard_indices"]


def sample_seeds(base_seed: int, index: int) -> tuple[int, int]:
    """The two 64-bit seeds of sample ``index``: ``(pick seed, texture seed)``.

    A hash of ``(base_seed, index)`` by :class:`numpy.random.SeedSequence`, so neighbouring
    indices get unrelated seeds.

    Examples
    --------
    >>> sample_seeds(0, 1) == sample_seeds(0, 1) != sample_seeds(0, 2)
    True
    """
    state = np.random.SeedSequence([int(base_seed), int(index)]).generate_state(2, dtype=np.uint64)
    return int(state[0]), int(state[1])


def shard_indices(start: int, stop: int | None, rank: int, world_size: int, worker: int = 0,
                  num_workers: int = 1) -> Iterator[int]:
    """Indices ``i`` in ``[start, stop)`` of one rank's worker: ``i = start + rank + world_size·(worker + num_workers·k)``.

    ``stop=None`` is endless. Over all ``(rank, worker)`` the shards partition the range.

    Examples
    --------
    >>> sorted(list(shard_indices(0, 10, 0, 2, 0, 2)) + list(shard_indices(0, 10, 0, 2, 1, 2)))
    [0, 2, 4, 6, 8]
    """
    step = world_size * num_workers
    i = start + rank + world_size * worker
    while stop is None or i < stop:
        yield i
        i += step


def _check_angles(t: torch.Tensor) -> torch.Tensor:
    if t.dim() != 2 or t.shape[1] != 4 or t.shape[0] < 1:
        raise ValueError(f"directions must be an (N, 4) tensor of (theta_i, phi_i, theta_v, phi_v) degrees, "
                         f"got shape {tuple(t.shape)}")
    t = t.to(torch.float64).cpu()
    if not torch.isfinite(t).all():
        raise ValueError("directions contain NaN/Inf")
    th = t[:, [0, 2]]
    if (th < 0).any() or (th > 90).any():
        raise ValueError(f"direction thetas must be in [0, 90] degrees, got range [{float(th.min()):g}, {float(th.max()):g}]")
    return t


class _ParamsSource:
    """Plain factor-model params: each batch entry is one texture class (``params_id`` = its index)."""

    def __init__(self, params: FactorParams, synthesizer: nn.Module | None):
        if params.model not in _REGISTRY:
            raise ValueError(f"factor model {params.model!r} is not registered; known: {sorted(_REGISTRY)}")
        B = params.batch_size
        if synthesizer is None:
            cls = _REGISTRY[params.model][1]
            # The SAR filter cache is an LRU: it must hold every entry, or a stream that cycles
            # through more entries than the cache rebuilds a filter on nearly every sample.
            sig = inspect.signature(cls).parameters
            kw = {"cache_size": max(8, B)} if "cache_size" in sig else {}
            if "draw" in sig:  # the SAR's Cholesky draw: a one-time factorisation, cheaper samples
                kw["draw"] = "cholesky"
            if "match_power" in sig:  # a training set needs the expected spectrum exact, not each draw's power
                kw["match_power"] = False
            synthesizer = cls(**kw)
        elif not callable(synthesizer):
            raise TypeError(f"synthesizer must be callable (an nn.Module), got {type(synthesizer).__name__}")
        self.entries = [params.select(b) for b in range(B)]  # selected once: no per-sample copies
        self.synthesizer = synthesizer
        self.device = params.device

    def __len__(self) -> int:
        return len(self.entries)

    def draw(self, pick: torch.Generator, tex: torch.Generator, size, opts) -> tuple[torch.Tensor, int, torch.Tensor]:
        b = int(torch.randint(len(self.entries), (1,), generator=pick)) if len(self.entries) > 1 else 0
        img = self.synthesizer(self.entries[b], size=size, generator=tex)[0]
        # Plain params carry no directions: NaN marks "not applicable" (documented).
        return img, b, torch.full((4,), math.nan, dtype=torch.float64)


class _ModelSource:
    """A whole material model (``synthesize``, ``cluster_of``): ``params_id`` = the cluster."""

    def __init__(self, model: Any, directions):
        self.model = model
        self.device = torch.device(getattr(model, "device", "cpu"))
        self.table: torch.Tensor | None = None
        if isinstance(directions, torch.Tensor):
            self.table = _check_angles(directions)
        elif directions == "measured":
            views, lights = getattr(model, "view_angles", None), getattr(model, "light_angles", None)
            if views is None or lights is None:
                raise ValueError(f"directions='measured' needs a fitted model with view_angles and light_angles; "
                                 f"{type(model).__name__} has none: pass directions='uniform' or an (N, 4) tensor")
            views = torch.as_tensor(views, dtype=torch.float64).cpu()
            lights = torch.as_tensor(lights, dtype=torch.float64).cpu()
            # Row v * L + l: light l, view v, in the (theta_i, phi_i, theta_v, phi_v) order.
            V, L = views.shape[0], lights.shape[0]
            self.table = _check_angles(torch.cat([lights.repeat(V, 1), views.repeat_interleave(L, 0)], 1))
        elif directions != "uniform":
            raise ValueError(f"directions must be 'measured', 'uniform' or an (N, 4) tensor, got {directions!r}")

    def _directions(self, pick: torch.Generator) -> torch.Tensor:
        if self.table is not None:
            n = self.table.shape[0]
            return self.table[int(torch.randint(n, (1,), generator=pick)) if n > 1 else 0]
        # Uniform in solid angle on the hemisphere: cos θ ~ U(0, 1], φ ~ U[0, 360).
        u = torch.rand(4, generator=pick, dtype=torch.float64)
        theta = torch.rad2deg(torch.acos(1 - u[[0, 2]]))
        phi = 360 * u[[1, 3]]
        return torch.stack([theta[0], phi[0], theta[1], phi[1]])

    def draw(self, pick: torch.Generator, tex: torch.Generator, size, opts) -> tuple[torch.Tensor, int, torch.Tensor]:
        d = self._directions(pick)
        ti, pi, tv, pv = d.tolist()
        img = self.model.synthesize(ti, pi, tv, pv, size=size, generator=tex, **opts)
        k = int(torch.as_tensor(self.model.cluster_of(ti, pi, tv, pv)).reshape(-1)[0])
        return img, k, d


class TextureStream(IterableDataset):
    """Reproducible training samples ``(image, params id, directions)`` from fitted models.

    Parameters
    ----------
    models : model, params, ``(params, synthesizer)`` or a list of them
        Whole material models (BTF-SAR-like: ``synthesize(theta_i, phi_i, theta_v, phi_v,
        size, generator)`` and ``cluster_of``), and/or plain factor-model params
        (:class:`~torchbtf.FactorParams`, synthesized by their registered synthesizer or the
        one given with them).
    size : (H, W) or int
        Image size.
    length : int, optional
        Number of samples (indices ``0 .. length-1``); ``None`` (default) is endless.
    base_seed : int
        Non-negative seed; sample ``i`` depends on ``(base_seed, i)`` only.
    directions : {"measured", "uniform"} or Tensor ``(N, 4)``
        Direction pairs ``(theta_i, phi_i, theta_v, phi_v)`` (degrees) drawn for whole
        models: uniformly among the model's measured pairs (its ``view_angles`` ×
        ``light_angles``), uniformly in solid angle on both hemispheres, or uniformly among the
        rows of the tensor. Plain params have no directions: their ``"directions"`` is NaN.
    rank, world_size : int, optional
        This process's shard; read from :mod:`torch.distributed` when it is initialised
        (at construction, or else at iteration), otherwise ``0`` and ``1``. With worker start
        methods other than fork, construct the stream after ``init_process_group`` or pass
        them.
    dtype : torch.dtype
        Floating dtype of the images.
    weights : sequence of float, optional
        Relative probability of each model (default uniform).
    synthesize_options : dict, optional
        Extra keyword arguments of whole models' ``synthesize`` (e.g. ``{"shading": "bump"}``).

    Items are dicts ``{"image": (C, H, W), "model": int, "params_id": int, "directions":
    (4,) float64 degrees, "index": int}``; ``params_id`` is the cluster of a whole model or
    the batch entry of plain params.

    Shape:
        ``image``: ``(C, H, W)`` in ``dtype``, on the model's device.

    Examples
    --------
    >>> import torch
    >>> from torchbtf import SAREstimator, Support
    >>> p = SAREstimator(Support.nearest(1, planes=1))(torch.rand(2, 1, 16, 16))
    >>> ds = TextureStream(p, size=(8, 8), length=4, base_seed=1)
    >>> [s["index"] for s in ds], ds.sample(2)["image"].shape
    ([0, 1, 2, 3], torch.Size([1, 8, 8]))
    >>> bool(torch.equal(next(iter(ds))["image"], ds.sample(0)["image"]))
    True
    """

    def __init__(self, models, size=(256, 256), length: int | None = None, base_seed: int = 0,
                 directions: str | torch.Tensor = "measured", rank: int | None = None,
                 world_size: int | None = None, dtype: torch.dtype = torch.float32,
                 weights: Sequence[float] | None = None, synthesize_options: dict | None = None):
        super().__init__()
        self.size = check_size(size)
        if length is not None and (isinstance(length, bool) or not isinstance(length, int) or length < 0):
            raise ValueError(f"length must be a non-negative int or None, got {length!r}")
        if isinstance(base_seed, bool) or not isinstance(base_seed, (int, np.integer)) or base_seed < 0:
            raise ValueError(f"base_seed must be a non-negative int, got {base_seed!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.length, self.base_seed, self.dtype = length, int(base_seed), dtype
        self.synthesize_options = dict(synthesize_options or {})
        items = list(models) if isinstance(models, (list, tuple)) and not _is_pair(models) else [models]
        if not items:
            raise ValueError("models is empty: give at least one fitted model or params")
        self.sources: list[_ParamsSource | _ModelSource] = [self._source(m, directions, k) for k, m in enumerate(items)]
        if weights is None:
            self.weights = None
        else:
            w = torch.as_tensor(weights, dtype=torch.float64).flatten()
            if w.numel() != len(self.sources) or not torch.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise ValueError(f"weights must be {len(self.sources)} non-negative finite numbers with a positive sum, "
                                 f"got {list(map(float, w))}")
            self.weights = w / w.sum()
        self._rank_given = rank is not None or world_size is not None
        self.rank, self.world_size = self._resolve(rank, world_size)

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _source(m, directions, k: int):
        if _is_pair(m):
            return _ParamsSource(m[0], m[1])
        if isinstance(m, FactorParams):
            return _ParamsSource(m, None)
        if callable(getattr(m, "synthesize", None)) and callable(getattr(m, "cluster_of", None)):
            return _ModelSource(m, directions)
        raise TypeError(f"models[{k}] must be a fitted whole model (synthesize, cluster_of), FactorParams or "
                        f"(FactorParams, synthesizer), got {type(m).__name__}")

    @staticmethod
    def _resolve(rank, world_size) -> tuple[int, int]:
        dist = torch.distributed
        live = dist.is_available() and dist.is_initialized()
        if world_size is None:
            world_size = dist.get_world_size() if live else 1
        if rank is None:
            rank = dist.get_rank() if live else 0
        if isinstance(world_size, bool) or not isinstance(world_size, int) or world_size < 1:
            raise ValueError(f"world_size must be a positive int, got {world_size!r}")
        if isinstance(rank, bool) or not isinstance(rank, int) or not 0 <= rank < world_size:
            raise ValueError(f"rank must be an int in [0, {world_size}), got {rank!r}")
        return rank, world_size

    # ------------------------------------------------------------------ samples
    def sample(self, index: int) -> dict[str, Any]:
        """Sample ``index`` of the global sequence (the same whatever the rank or worker).

        Raises
        ------
        IndexError
            if ``index`` is negative or not below ``length``.
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an int, got {type(index).__name__}")
        index = int(index)
        if index < 0 or (self.length is not None and index >= self.length):
            raise IndexError(f"sample index {index} out of range for length {self.length}")
        s_pick, s_tex = sample_seeds(self.base_seed, index)
        pick = torch.Generator().manual_seed(s_pick)
        if len(self.sources) == 1:
            m = 0
        elif self.weights is None:
            m = int(torch.randint(len(self.sources), (1,), generator=pick))
        else:
            m = int(torch.multinomial(self.weights, 1, generator=pick))
        src = self.sources[m]
        tex = torch.Generator(device=src.device).manual_seed(s_tex)
        img, pid, d = src.draw(pick, tex, self.size, self.synthesize_options)
        if tuple(img.shape[-2:]) != self.size or img.dim() != 3:
            raise ValueError(f"model {m} returned an image of shape {tuple(img.shape)}, expected (C, {self.size[0]}, "
                             f"{self.size[1]})")
        return {"image": img.to(self.dtype), "model": m, "params_id": pid, "directions": d, "index": index}

    def indices(self, worker: int = 0, num_workers: int = 1) -> Iterator[int]:
        """The global indices this rank's ``worker`` (of ``num_workers``) yields, in order."""
        return shard_indices(0, self.length, self.rank, self.world_size, worker, num_workers)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        dist = torch.distributed
        if not self._rank_given and dist.is_available() and dist.is_initialized():
            # Initialised after construction (fork workers inherit it; spawned ones keep the
            # values resolved in the parent at construction).
            self.rank, self.world_size = self._resolve(None, None)
        info = get_worker_info()
        worker, n = (0, 1) if info is None else (info.id, info.num_workers)
        for i in self.indices(worker, n):
            yield self.sample(i)

    def __len__(self) -> int:
        """Samples this rank yields (over all its workers); an endless stream has no length."""
        if self.length is None:
            raise TypeError("an endless TextureStream (length=None) has no len()")
        return len(range(self.rank, self.length, self.world_size))

    def __repr__(self) -> str:
        kinds = [type(s.model).__name__ if isinstance(s, _ModelSource) else f"{s.entries[0].model}[{len(s)}]"
                 for s in self.sources]
        return (f"TextureStream({kinds}, size={self.size}, length={self.length}, base_seed={self.base_seed}, "
                f"rank={self.rank}/{self.world_size})")


def _is_pair(m) -> bool:
    return isinstance(m, tuple) and len(m) == 2 and isinstance(m[0], FactorParams) and not isinstance(m[1], FactorParams)
