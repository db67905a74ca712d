"""Stationary region: membership along segments on an oversampled grid, margins, shrinking."""
import math

import pytest
import torch

from torchbtf import Support
from torchbtf.models.region import StationaryRegion, check_grid
from torchbtf.models.sar import sar_det, sar_region


def test_check_grid_oversamples_the_data_grid_and_is_bounded():
    assert check_grid((100, 40)) == (200, 80)
    assert check_grid((16, 16)) == (64, 64)
    assert check_grid((800, 800)) == (512, 512)
    assert check_grid((16, 16), radius=8) == (128, 128)


def test_isotropic_boundary_is_found_to_bisection_precision():
    # 1 − 2a(cos ω1 + cos ω2) vanishes first at ω = 0 when 4a = 1.
    sup = Support.hierarchical(1, planes=1)
    region = sar_region(sup, (64, 64))
    a = torch.tensor([[0.2] * 4, [0.3] * 4], dtype=torch.float64)
    assert region.contains(a).tolist() == [True, False]
    c = region.shrink(a, tol=1e-9)
    assert float(c[0]) == 1.0 and abs(float(c[1]) - 0.25 / 0.3) < 1e-6
    assert float(region.margin(a[:1])) == pytest.approx(1 - 0.8, abs=1e-12)


def test_a_zero_between_the_grid_frequencies_is_seen():
    # 1 − a z − b z² (z = e^{iω2}) with a = 2c·cos θ, b = −c: for c = 1 its zeros are on the
    # unit circle at ω2 = ±θ = ±108°, between the points of a width-4 data grid and of the
    # 64-point check grid alike. Beyond c = 1 the zeros are inside: the model is outside the
    # region although |det| stays well away from 0 on both grids; the winding number sees it
    # once the grid resolves the loop past the zero (here from c ≈ 1.11 on).
    sup = Support({(0, 0): [(0, 1), (0, 2)]}, 1)
    theta = 2 * math.pi * 0.3

    def coef(c):
        return torch.tensor([[2 * c * math.cos(theta), -c]], dtype=torch.float64)

    assert float(sar_det(coef(1.3), sup, (4, 4)).abs().min()) > 0.2
    assert float(sar_det(coef(1.3), sup, (64, 64)).abs().min()) > 0.2
    region = sar_region(sup, check_grid((4, 4)))
    assert region.contains(coef(0.95)).item() and not region.contains(coef(1.3)).item()
    assert 1.0 <= float(region.shrink(coef(1.3))) * 1.3 < 1.15
    # Also a step from inside: every optimiser step is checked the same way.
    assert float(region.segment(coef(0.95), coef(1.3))) == -1
    assert float(region.segment(coef(0.5), coef(0.95))) > 0


def test_segment_check_rejects_a_step_across_a_zero_and_accepts_a_near_miss():
    w = torch.linspace(0, 2 * math.pi, 257, dtype=torch.float64)[:-1]
    # det(a) = 1 − a1 e^{iω} − a2: complex; a straight step from (0, 0.5) to (0, 1.5) passes
    # through det = 0 at ω = ... only if a1 = 0 and a2 = 1 (real): rejected.
    region = StationaryRegion(lambda a: 1 - a[:, :1] * torch.exp(1j * w) - a[:, 1:], tol=1e-9)
    start = torch.tensor([[0.0, 0.5]], dtype=torch.float64)
    assert float(region.segment(start, torch.tensor([[0.0, 1.5]], dtype=torch.float64))) == -1
    # A step that passes 1e-3 away from every zero is accepted, whatever the phase does.
    near = region.segment(torch.tensor([[0.3, 0.0]], dtype=torch.float64), torch.tensor([[0.3, 0.69]], dtype=torch.float64))
    assert float(near) > 0


def test_affine_real_determinant_is_exact():
    # GMRF-like: 1 − c·φ(ω), valid iff φ < 1 everywhere; the shrink factor is 1 / max φ.
    phi = torch.tensor([[0.5, 2.5, -1.0, 1.7]], dtype=torch.float64)
    region = StationaryRegion(lambda a: 1 - a[:, :1] * phi, tol=1e-12)
    c = region.shrink(torch.ones(1, 1, dtype=torch.float64), tol=1e-12, steps=40)
    assert abs(float(c) - 1 / 2.5) < 1e-10
    assert region.contains(torch.tensor([[0.39]], dtype=torch.float64)).item()
    assert not region.contains(torch.tensor([[0.41]], dtype=torch.float64)).item()


def test_shrink_respects_an_extra_condition():
    w = torch.linspace(0, 2 * math.pi, 65, dtype=torch.float64)[:-1]
    region = StationaryRegion(lambda a: 1 - 2 * a[:, :1] * torch.cos(w), tol=1e-9)
    a = torch.tensor([[0.4], [0.45]], dtype=torch.float64)
    c = region.shrink(a, accept=lambda c: c * a[:, 0] <= 0.3)
    assert torch.allclose(c, torch.tensor([0.75, 0.3 / 0.45], dtype=torch.float64), atol=1e-6)
    assert bool((c * a[:, 0] <= 0.3).all())


def _full1_region(n=64):
    sup = Support.hierarchical(1, planes=3, kind="full")
    return sup, sar_region(sup, (n, n))


def test_fast_winding_agrees_with_the_phases():
    # Loops in one half-plane skip the phases; the answer must be the phase count's.
    _, region = _full1_region()
    g = torch.Generator().manual_seed(0)
    coef = 0.35 * torch.randn(24, 39, generator=g, dtype=torch.float64)
    d = region.det(coef)
    fast = region._winding_ok(d)
    exact = region._winding_ok_exact(d.reshape(24, *d.shape[-2:]), False)
    assert torch.equal(fast, exact) and not bool(fast.all()) and bool(fast.any())


def _reference_windings(full: torch.Tensor, strict: bool) -> torch.Tensor:
    """Independent reference: per image, every row and column loop of the full grid ``(B, H, W)``
    by its phase steps ``angle(v[k+1] / v[k])`` (torch.angle), unresolved loops (a step of π/2
    or more) failing only when ``strict``."""
    out = []
    for v in full:
        ok = True
        for loops in (v, v.T):  # rows, then columns
            steps = torch.angle(torch.roll(loops, -1, -1) / loops)
            n = torch.round(steps.sum(-1) / (2 * math.pi)).abs()
            resolved = steps.abs().amax(-1) < math.pi / 2
            bad = torch.where(resolved, n > 0, torch.full_like(resolved, strict))
            ok = ok and not bool(bad.any())
        out.append(ok)
    return torch.tensor(out)


@pytest.mark.parametrize("shape", [(16, 16), (15, 17), (9, 8), (12, 7)])
@pytest.mark.parametrize("strict", [False, True])
def test_winding_test_agrees_with_the_phase_angles_of_the_full_loops(shape, strict):
    # The quadrant-turn count (no atan2) against the phase angles of the loops built explicitly:
    # the half layout's rows completed by Hermitian symmetry, and a full-layout region.
    H, W = shape
    g = torch.Generator().manual_seed(H * W)
    t1 = torch.arange(H, dtype=torch.float64)[:, None] * 2 * math.pi / H
    t2 = torch.arange(W, dtype=torch.float64)[None, :] * 2 * math.pi / W
    # Real-coefficient trigonometric polynomials (Hermitian: d(-ω) = conj d(ω)), some winding.
    full = torch.ones(60, H, W, dtype=torch.complex128) * torch.linspace(0.05, 3, 60, dtype=torch.float64)[:, None, None]
    for k1 in range(-2, 3):
        for k2 in range(-2, 3):
            c = torch.randn(60, generator=g, dtype=torch.float64) / (1 + k1 * k1 + k2 * k2)
            full = full + c[:, None, None] * torch.exp(1j * (k1 * t1 + k2 * t2))
    ref = _reference_windings(full, strict)
    assert 5 < int(ref.sum()) < 55  # both answers occur
    half = StationaryRegion(lambda c: c, 1e-7, grid=(H, W), layout="half")
    assert torch.equal(half._winding_ok_exact(full[..., : W // 2 + 1].contiguous(), strict), ref)
    whole = StationaryRegion(lambda c: c, 1e-7, grid=(H, W), layout="full")
    assert torch.equal(whole._winding_ok_exact(full, strict), ref)


def test_screened_chord_test_equals_the_projection():
    g = torch.Generator().manual_seed(1)
    d0 = torch.randn(8, 32, 17, generator=g, dtype=torch.complex128)
    d1 = d0 + torch.linspace(0.05, 3, 8, dtype=torch.float64)[:, None, None] * torch.randn(
        8, 32, 17, generator=g, dtype=torch.complex128)
    for tol in (1e-3, 0.05):
        v = d1 - d0
        t = (-(d0.conj() * v).real / (v.abs() ** 2)).clamp(0, 1)
        want = (d0 + t * v).abs().flatten(1).amin(1) >= tol
        assert torch.equal(StationaryRegion._interval(d0, d1, tol), want)


def test_horner_line_matches_the_determinant():
    sup, region = _full1_region()
    g = torch.Generator().manual_seed(2)
    a, b = 0.1 * torch.randn(2, 1, 39, generator=g, dtype=torch.float64)
    line = region._line(a, b - a)
    for c in (0.0, 0.3, 1.0):
        want = sar_det(a + c * (b - a), sup, (64, 64))
        assert torch.allclose(line(torch.tensor([c], dtype=torch.float64)), want, atol=1e-12, rtol=0)


def test_step_decides_as_the_segment_check_and_certifies_short_steps():
    _, region = _full1_region()
    g = torch.Generator().manual_seed(3)
    start = 0.05 * torch.randn(16, 39, generator=g, dtype=torch.float64)
    ends = start + torch.logspace(-4, 0.5, 16, dtype=torch.float64)[:, None] * torch.randn(
        16, 39, generator=g, dtype=torch.float64)
    d0 = region.det(start)
    m0 = region.margin(start)
    thr = torch.clamp(0.1 * m0, min=region.tol)
    ok, d_end, m_end = region.step(start, ends, thr, det_start=d0)
    assert torch.equal(ok, region.segment(start, ends, samples=2, det_start=d0) >= thr)
    assert not bool(ok.all()) and bool(ok[:8].all())  # long steps fail, short ones pass
    assert torch.allclose(d_end, region.det(ends), atol=1e-12, rtol=0)
    assert torch.allclose(m_end, region.margin(ends), atol=1e-12, rtol=0)
    # the certificate: a bound on how far det moves along the step, at every frequency
    bound = region.step_bound(start, ends)
    for c in (0.5, 1.0):
        moved = (region.det(start + c * (ends - start)) - d0).abs().flatten(1).amax(1)
        assert bool((moved <= bound).all())


def test_shrink_into_equals_contains_then_shrink():
    _, region = _full1_region()
    g = torch.Generator().manual_seed(4)
    coef = 0.3 * torch.randn(6, 39, generator=g, dtype=torch.float64)
    inside = region.contains(coef, samples=8)
    c = region.shrink_into(coef, samples=8, steps=8)
    assert torch.equal(c >= 1, inside) and bool((~inside).any())
    assert torch.equal(c[~inside], region.shrink(coef[~inside], samples=8, steps=8))


def test_contains_is_the_point_test_where_there_is_one():
    # The path from 0 can never accept a point the point test rejects (its last sample is the
    # point): contains skips the walk, with the same answers as point test or walk.
    _, region = _full1_region()
    g = torch.Generator().manual_seed(7)
    coef = 0.3 * torch.randn(12, 39, generator=g, dtype=torch.float64)
    walk = region._point_ok(region.det(coef), region.tol) | (region.shrink(coef, steps=0) >= 1)
    got = region.contains(coef)
    assert torch.equal(got, walk) and bool(got.any()) and bool((~got).any())


def _bisection(region, coef, tol, samples=16, steps=24):
    """The plain bisection of the path check (the reference of the shrink's secant steps)."""
    ray = region._ray(coef)
    good = torch.zeros(coef.shape[0], dtype=torch.float64)
    for k in range(1, samples + 1):
        c = torch.full_like(good, k / samples)
        if not bool((region._path_ok(ray, good, c, ray(good), ray(c), tol) & region._winding_ok(ray(c))).all()):
            break
        good = c
    hi = good + 1 / samples
    for _ in range(steps):
        mid = 0.5 * (good + hi)
        ok = region._path_ok(ray, good, mid, ray(good), ray(mid), tol) & region._winding_ok(ray(mid))
        good, hi = torch.where(ok, mid, good), torch.where(ok, hi, mid)
    return good


def test_shrink_finds_a_near_unit_root_boundary_to_bisection_precision_in_fewer_checks():
    # A colour SAR just outside: the failure is a small |det| (the secant steps' case).
    _, region = _full1_region()
    coef = 0.3 * torch.randn(1, 39, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    c0 = float(region.shrink(coef, tol=1e-6))
    coef = coef * c0 * 1.02  # the boundary at c ≈ 0.98
    calls = []
    wind = region._winding_ok
    region._winding_ok = lambda d, strict=False: calls.append(1) or wind(d, strict)  # one per trial point
    c = region.shrink(coef, tol=1e-6)
    n_secant = len(calls)
    region._winding_ok = wind
    ref = _bisection(region, coef, 1e-6)
    eps = 2.0 ** -24 / 16
    assert abs(float(c) - float(ref)) <= 2 * eps and 0.9 < float(c) < 1.0
    assert bool(region.contains(coef * c, tol=1e-6)) and not bool(region.contains(coef * (c + 2 * eps), tol=1e-6))
    assert n_secant <= 16 + 14  # the samples + 24 bisection steps would be 16 + 24 trial points
