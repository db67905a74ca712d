"""The factor-model interface: params dataclasses, the registry and ``factor_model``.

Every factor model (SAR, CAR, GMRF) is three pieces with the same call shapes:

- an estimator ``nn.Module`` whose ``forward(x)`` maps an image batch ``(B, C, H, W)`` to params;
- a frozen params dataclass of tensors (batched over B) that saves, loads and moves devices;
- a synthesizer ``nn.Module`` whose ``forward(params, size, generator=None)`` returns
  ``(B, C, H, W)``.

``factor_model(name, **options)`` bundles them so the BTF pipeline can switch models by name.
"""
from __future__ import annotations

import dataclasses
import json
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, ClassVar

import torch
from torch import nn

from ..support import Support

__all__ = [
    "ConvergenceWarning",
    "FactorModel",
    "FactorParams",
    "FilterCache",
    "UnstableModelError",
    "available_models",
    "check_images",
    "check_size",
    "check_texture",
    "factor_model",
    "params_from_state",
    "register",
    "shrink_to_valid",
    "state_nbytes",
]


class UnstableModelError(ValueError):
    """The model's parameters do not define a valid (stable) random field."""


class ConvergenceWarning(UserWarning):
    """An iterative estimator stopped before its convergence criterion was met."""


def check_images(x: torch.Tensor, name: str = "x", min_size: int = 4) -> torch.Tensor:
    """Validate an image batch ``(B, C, H, W)``: floating, finite, large enough.

    A ``(C, H, W)`` image is promoted to a batch of one.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor, got {x.dtype}")
    if x.shape[-2] < min_size or x.shape[-1] < min_size:
        raise ValueError(f"{name} is {x.shape[-2]}x{x.shape[-1]}, smaller than the minimum {min_size}x{min_size}")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name} has an empty batch or channel dimension: {tuple(x.shape)}")
    # Fast path: a finite sum implies finite entries; only an infinite sum needs the full check.
    if not torch.isfinite(x.sum()) and not torch.isfinite(x).all():
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} contains {bad} NaN/Inf values")
    return x


def check_texture(var: torch.Tensor, mean: torch.Tensor, dtype: torch.dtype, what: str = "plane") -> None:
    """Raise ``ValueError`` for constant planes: nothing for a random field to model.

    A plane is constant when its standard deviation is below the resolution of the input's
    dtype at its level (``std <= 4·eps·sqrt(mean² + var)``): variation below the rounding of
    the input is not texture. The same rule for every model.

    Shape:
        ``var``, ``mean``: ``(B, C)``.
    """
    eps = torch.finfo(dtype if dtype.is_floating_point else torch.float64).eps
    v, m = var.to(torch.float64), mean.to(torch.float64)
    flat = v <= (4 * eps) ** 2 * (m * m + v)
    if flat.any():
        b, c = flat.nonzero()[0].tolist()
        raise ValueError(f"image {b} {what} {c} is constant (variance {float(v[b, c]):.3g}): "
                         "a random-field model needs texture")


def check_size(size) -> tuple[int, int]:
    """Validate an output size ``(H, W)`` (or an int for a square)."""
    if isinstance(size, int):
        size = (size, size)
    try:
        h, w = (int(v) for v in size)
    except OverflowError:  # int(inf)
        raise ValueError(f"size must be two positive finite ints, got {size!r}") from None
    except (TypeError, ValueError):
        raise TypeError(f"size must be (H, W), got {size!r}") from None
    if h < 1 or w < 1 or (h, w) != tuple(size):
        raise ValueError(f"size must be two positive ints, got {size!r}")
    return h, w


@dataclasses.dataclass(frozen=True)
class FactorParams:
    """Base of every model's params: a frozen dataclass of tensors plus a support.

    Subclasses declare tensor fields (batched along dim 0), a ``support`` field and optional
    scalar/str metadata fields. ``to_state``/``from_state`` turn them into a flat dict of
    tensors plus JSON metadata (no pickle), the same way for every model.
    """

    model: ClassVar[str] = "base"

    # -- generic helpers over dataclass fields -------------------------------------------
    def _check_finite(self) -> None:
        """Every tensor field float32/float64 and finite: NaN/Inf params would synthesize NaN fields silently."""
        for name, t in self._tensor_fields().items():
            if t.dtype not in (torch.float32, torch.float64):  # FFTs and solves need float32/64
                raise TypeError(f"{type(self).__name__}.{name} must be float32 or float64, got {t.dtype}")
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise ValueError(f"{type(self).__name__}.{name} contains NaN/Inf")

    def _tensor_fields(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), torch.Tensor)}

    @property
    def batch_size(self) -> int:
        return next(iter(self._tensor_fields().values())).shape[0]

    @property
    def device(self) -> torch.device:
        return next(iter(self._tensor_fields().values())).device

    @property
    def dtype(self) -> torch.dtype:
        return next(iter(self._tensor_fields().values())).dtype

    def to(self, *args, **kwargs):
        """Move/cast every tensor (like ``Tensor.to``); returns new params."""
        return dataclasses.replace(self, **{k: v.to(*args, **kwargs) for k, v in self._tensor_fields().items()})

    def select(self, b) -> FactorParams:
        """Params of the batch entries ``b`` (int, slice or index tensor); keeps the batch dim."""
        if isinstance(b, int):
            b = slice(b, b + 1)
        return dataclasses.replace(self, **{k: v[b] for k, v in self._tensor_fields().items()})

    @classmethod
    def cat(cls, items: list[FactorParams]) -> FactorParams:
        """Concatenate params with the same support along the batch dimension."""
        if not items:
            raise ValueError("cat needs at least one params object")
        first = items[0]
        for p in items[1:]:
            if type(p) is not type(first) or getattr(p, "support", None) != getattr(first, "support", None):
                raise ValueError("cat needs params of the same model and support")
        return dataclasses.replace(first, **{k: torch.cat([getattr(p, k) for p in items]) for k in first._tensor_fields()})

    def to_state(self, prefix: str = "") -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Flat tensors and JSON-able metadata; inverse of :func:`params_from_state`."""
        tensors = {prefix + k: v.detach().cpu().contiguous() for k, v in self._tensor_fields().items()}
        meta: dict[str, Any] = {"model": self.model}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                continue
            if isinstance(v, Support):
                meta[f.name] = {"__support__": v.to_dict()}
            else:
                json.dumps(v)  # raises for non-serializable metadata
                meta[f.name] = v
        return tensors, meta

    @classmethod
    def from_state(cls, tensors: dict[str, torch.Tensor], meta: dict[str, Any], prefix: str = ""):
        kwargs = {}
        for f in dataclasses.fields(cls):
            if prefix + f.name in tensors:
                kwargs[f.name] = tensors[prefix + f.name]
            elif f.name in meta:
                v = meta[f.name]
                kwargs[f.name] = Support.from_dict(v["__support__"]) if isinstance(v, dict) and "__support__" in v else v
        try:
            return cls(**kwargs)
        except TypeError as e:
            raise ValueError(f"incomplete {cls.model} params state: {e}") from e

    def to_dict(self, b: int = 0) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError


_REGISTRY: dict[str, tuple[type[nn.Module], type[nn.Module], type[FactorParams]]] = {}


def register(name: str, estimator: type[nn.Module], synthesizer: type[nn.Module], params: type[FactorParams]) -> None:
    """Register a factor model under ``name`` (estimator, synthesizer, params classes)."""
    _REGISTRY[name] = (estimator, synthesizer, params)


def available_models() -> list[str]:
    return sorted(_REGISTRY)


def params_from_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any], prefix: str = "") -> FactorParams:
    """Rebuild params of any registered model from :meth:`FactorParams.to_state` output."""
    name = meta.get("model")
    if name not in _REGISTRY:
        raise ValueError(f"unknown factor model {name!r} in saved params; known: {available_models()}")
    return _REGISTRY[name][2].from_state(tensors, meta, prefix)


def state_nbytes(params) -> int:
    """Bytes of a model as stored: its float32 parameter tensors plus the JSON of its supports.

    ``params``: anything with ``to_state()`` (factor params, :class:`~torchbtf.MultiscaleParams`);
    the supports are every ``"support"`` entry of the state's metadata, at any depth. The size
    the issue's 4 kB budget and ``benchmarks/real_textures.py`` count.
    """
    tensors, meta = params.to_state()

    def supports(m):
        if isinstance(m, dict):
            return [v for k, v in m.items() if k == "support"] + [s for k, v in m.items() if k != "support"
                                                                  for s in supports(v)]
        return [s for v in m for s in supports(v)] if isinstance(m, list) else []

    return sum(4 * t.numel() for t in tensors.values()) + len(json.dumps(supports(meta), sort_keys=True))


class FactorModel:
    """An estimator and a synthesizer of one model, switchable by name.

    Examples
    --------
    >>> import torch, torchbtf
    >>> fm = torchbtf.factor_model("sar", support=torchbtf.Support.nearest(3, planes=3))
    >>> p = fm.fit(torch.rand(1, 3, 32, 32, dtype=torch.float64))
    >>> fm.sample(p, (64, 64), generator=torch.Generator().manual_seed(0)).shape
    torch.Size([1, 3, 64, 64])
    """

    def __init__(self, name: str, estimator: nn.Module, synthesizer: nn.Module):
        self.name = name
        self.estimator = estimator
        self.synthesizer = synthesizer

    def fit(self, x: torch.Tensor) -> FactorParams:
        return self.estimator(x)

    def sample(self, params: FactorParams, size, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.synthesizer(params, size=size, generator=generator)

    def __repr__(self) -> str:
        return f"FactorModel({self.name!r}, estimator={self.estimator!r})"


def factor_model(name: str, synthesizer_options: dict | None = None, **options) -> FactorModel:
    """A :class:`FactorModel` for a registered model name; ``options`` go to the estimator.

    The built-in models (``"sar"``, ``"car"``, ``"gmrf"``) are registered by
    :mod:`torchbtf.models` itself, which Python imports before this module: this module does
    not import its implementations.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown factor model {name!r}; choose one of {available_models()}")
    est, syn, _ = _REGISTRY[name]
    return FactorModel(name, est(**options), syn(**(synthesizer_options or {})))


def shrink_to_valid(measure: Callable[[float], torch.Tensor], tol: float, steps: int = 40) -> float:
    """Largest factor ``c`` in (0, 1] with ``measure(c) >= tol`` for all batch entries.

    ``measure(c)`` returns the validity measure (e.g. ``min_t |det Λ_t|``) of the coefficients
    scaled by ``c``; ``c = 0`` is the white-noise model and always valid. Bisection: the result
    is within ``2**-steps`` of the boundary, on the valid side.
    """
    if bool((measure(1.0) >= tol).all()):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if bool((measure(mid) >= tol).all()):
            lo = mid
        else:
            hi = mid
    return lo


class FilterCache(OrderedDict):
    """The synthesizers' least-recently-used cache of spectral filters.

    ``fetch(key, build, size)`` returns the value under ``key`` (marking it the newest) or
    ``build()``'s, stored when ``size > 0`` with the oldest entries dropped beyond ``size``.

    Examples
    --------
    >>> c = FilterCache()
    >>> [c.fetch(k, lambda k=k: k * 10, 2) for k in (1, 2, 1, 3)], list(c)
    ([10, 20, 10, 30], [1, 3])
    """

    def fetch(self, key, build: Callable[[], Any], size: int):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = build()
        if size > 0:
            self[key] = value
            while len(self) > size:
                self.popitem(last=False)
        return value
