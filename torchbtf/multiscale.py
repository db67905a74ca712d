"""Multiscale factor models: one factor model per Laplacian-pyramid level (paper section 2.2).

Each level of the Laplacian pyramid of a texture is modelled by its own factor model (SAR, CAR
or GMRF); synthesis draws every level at its own size (level k at ``size / 2^k``) and collapses
the pyramid. ``skip_levels=j`` drops the ``j`` finest levels and returns the texture at
``size / 2^j``: the cheap version for small on-screen footprints.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import torch

from .models.base import (
    FactorModel,
    FactorParams,
    check_size,
    factor_model,
    params_from_state,
)
from .pyramid import collapse, laplacian_pyramid, level_sizes

__all__ = ["MultiscaleModel", "MultiscaleParams"]


@dataclasses.dataclass(frozen=True)
class MultiscaleParams:
    """Per-level factor-model params (finest first), each batched over the same B."""

    levels: tuple[FactorParams, ...]
    factor: str

    @property
    def batch_size(self) -> int:
        return self.levels[0].batch_size

    def select(self, b) -> MultiscaleParams:
        return MultiscaleParams(tuple(p.select(b) for p in self.levels), self.factor)

    def to(self, *args, **kwargs) -> MultiscaleParams:
        return MultiscaleParams(tuple(p.to(*args, **kwargs) for p in self.levels), self.factor)

    def to_state(self, prefix: str = "") -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        tensors: dict[str, torch.Tensor] = {}
        metas = []
        for k, p in enumerate(self.levels):
            t, m = p.to_state(f"{prefix}level{k}.")
            tensors.update(t)
            metas.append(m)
        return tensors, {"factor": self.factor, "levels": metas}

    @classmethod
    def from_state(cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any], prefix: str = "") -> MultiscaleParams:
        levels = tuple(params_from_state(tensors, m, f"{prefix}level{k}.") for k, m in enumerate(meta["levels"]))
        return cls(levels, meta["factor"])


class MultiscaleModel:
    """Fit and sample a Laplacian pyramid of factor models.

    Parameters
    ----------
    levels : int
        Pyramid levels (the last is the Gaussian residual).
    factor : {"sar", "car", "gmrf"}
    synthesizer_options : dict, optional
        Passed to each level's synthesizer (e.g. ``{"cache_size": 64}`` for SAR).
    **options
        Passed to each level's estimator (support, method, stabilize, ...).

    Shape:
        ``fit(x (B, C, H, W)) -> MultiscaleParams``; ``sample(params, (H, W)) -> (B, C, H, W)``.

    Examples
    --------
    >>> m = MultiscaleModel(levels=2, factor="sar", stabilize=True)
    >>> p = m.fit(torch.rand(2, 3, 32, 32))
    >>> m.sample(p, (48, 40), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([2, 3, 48, 40])
    """

    def __init__(self, levels: int = 3, factor: str = "sar", synthesizer_options: dict | None = None, **options):
        if not isinstance(levels, int) or levels < 1:
            raise ValueError(f"levels must be a positive int, got {levels!r}")
        self.levels = levels
        self.factor = factor
        self.models: list[FactorModel] = [factor_model(factor, synthesizer_options, **options) for _ in range(levels)]

    def fit(self, x: torch.Tensor) -> MultiscaleParams:
        bands = laplacian_pyramid(x, self.levels)
        return MultiscaleParams(tuple(m.fit(b) for m, b in zip(self.models, bands)), self.factor)

    def sample_bands(self, params: MultiscaleParams, size, generator: torch.Generator | None = None,
                     skip_levels: int = 0) -> list[torch.Tensor]:
        """Synthesized bands of levels ``skip_levels ..`` at their sizes (finest first)."""
        h, w = check_size(size)
        if len(params.levels) != self.levels:
            raise ValueError(f"params have {len(params.levels)} levels, the model {self.levels}")
        if not 0 <= skip_levels < self.levels:
            raise ValueError(f"skip_levels must be in [0, {self.levels}), got {skip_levels}")
        sizes = level_sizes((h, w), self.levels)
        return [self.models[k].sample(params.levels[k], sizes[k], generator=generator)
                for k in range(skip_levels, self.levels)]

    def sample(self, params: MultiscaleParams, size, generator: torch.Generator | None = None,
               skip_levels: int = 0) -> torch.Tensor:
        """Collapse the synthesized levels: ``(B, C, ceil(H / 2^j), ceil(W / 2^j))`` for ``j = skip_levels``."""
        return collapse(self.sample_bands(params, size, generator, skip_levels))
