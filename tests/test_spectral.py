"""Shared spectral helpers of the factor models: the band fit's congruence root and its inputs."""
import pytest
import torch

from torchbtf.models.spectral import (
    _congruence_root,
    _sym_sqrt,
    fit_colour_band,
    periodic_component,
)
from torchbtf.textures import real_texture

F64 = torch.float64


def _spd(n, C, g, ridge):
    A = torch.randn(n, C, C, generator=g, dtype=F64)
    return A @ A.transpose(-1, -2) + ridge * torch.eye(C, dtype=F64)


def test_congruence_root_solves_x_s_x_equals_t():
    g = torch.Generator().manual_seed(0)
    S, T = _spd(40, 3, g, 0.05), _spd(40, 3, g, 0.0)
    X = _congruence_root(S, T)
    assert torch.allclose(X, X.transpose(-1, -2), atol=1e-12)
    assert float(torch.linalg.eigvalsh(X).min()) > -1e-12
    assert float((X @ S @ X - T).abs().max() / T.abs().max()) < 1e-10
    # the two-square-roots form of the same matrix
    Sh, Si = _sym_sqrt(S, both=True)
    assert float((X - Si @ _sym_sqrt(Sh @ T @ Sh) @ Si).abs().max() / X.abs().max()) < 1e-10


def test_congruence_root_of_a_rank_one_target_keeps_its_rank():
    # identical colour planes: every ring's target is rank one; X S X must be too (no blow-up
    # in the null directions, the failure of the T^{1/2} (T^{1/2} S T^{1/2})^{-1/2} T^{1/2} form)
    g = torch.Generator().manual_seed(1)
    v = torch.randn(17, 3, 1, generator=g, dtype=F64)
    T, S = v @ v.transpose(-1, -2), _spd(17, 3, g, 0.1)
    X = _congruence_root(S, T)
    assert float((X @ S @ X - T).abs().max() / T.abs().max()) < 1e-8
    assert float(X.abs().max()) < 1e3


def test_congruence_root_falls_back_where_s_is_singular():
    g = torch.Generator().manual_seed(2)
    S, T = _spd(4, 3, g, 0.1), _spd(4, 3, g, 0.1)
    S[1] = torch.zeros(3, 3, dtype=F64)  # Cholesky fails: the floored two-roots form
    X = _congruence_root(S, T)
    assert bool(torch.isfinite(X).all())
    Sh, Si = _sym_sqrt(S[1:2], both=True)
    assert torch.allclose(X[1:2], Si @ _sym_sqrt(Sh @ T[1:2] @ Sh) @ Si)
    ok = [0, 2, 3]
    assert float((X[ok] @ S[ok] @ X[ok] - T[ok]).abs().max()) < 1e-10


def test_colour_band_fit_takes_the_periodic_spectrum_given():
    x = real_texture("coffee", "blur", 48, dtype=F64)
    raw = x - x.mean((-2, -1), keepdim=True)
    per = periodic_component(raw)
    Fm = torch.eye(3, dtype=torch.complex128).expand(1, 48, 25, 3, 3) * 0.1
    a = fit_colour_band(raw, Fm, periodic=per)
    b = fit_colour_band(raw, Fm, periodic=per, spectrum=torch.fft.rfft2(per))
    assert torch.allclose(a, b, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="rfft2 of the periodic planes"):
        fit_colour_band(raw, Fm, periodic=per, spectrum=torch.fft.rfft2(per)[..., :-1])
    with pytest.raises(ValueError, match="rfft2 of the periodic planes"):
        fit_colour_band(raw, Fm, spectrum=torch.fft.rfft2(per))
