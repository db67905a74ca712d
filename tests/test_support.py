import pytest
import torch

from torchbtf import Support


def test_hierarchical_orders():
    assert len(Support.hierarchical(1, planes=1).offsets[(0, 0)]) == 4
    assert len(Support.hierarchical(2, planes=1).offsets[(0, 0)]) == 8
    assert len(Support.hierarchical(3, planes=1).offsets[(0, 0)]) == 12
    s = Support.hierarchical(1, planes=3)  # instantaneous="lower": plane i uses planes j < i at (0, 0)
    assert s.offsets[(1, 0)] == ((0, 0), (-1, 0), (0, -1), (0, 1), (1, 0))  # (0,0) cross term first
    assert s.offsets[(0, 1)] == ((-1, 0), (0, -1), (0, 1), (1, 0))
    assert s.num_terms == 3 * 4 + 6 * 4 + 3
    assert Support.hierarchical(1, planes=3, instantaneous=True).num_terms == 3 * 4 + 6 * 5
    assert Support.hierarchical(1, planes=3, cross=False).num_terms == 12
    assert Support.hierarchical(1, planes=3, instantaneous=False).num_terms == 9 * 4


def test_subsets():
    s = Support.hierarchical(2, planes=2)
    c = s.causal()
    assert all(o[0] < 0 or (o[0] == 0 and o[1] < 0) for v in c.offsets.values() for o in v)
    assert c.offsets[(0, 0)] == ((-1, 0), (0, -1), (-1, -1), (-1, 1))
    h = s.symmetric_half()
    assert h.offsets[(0, 0)] == ((0, 1), (1, 0), (1, -1), (1, 1))
    assert s.diagonal().offsets.keys() == {(0, 0), (1, 1)}
    # Table 1 "3 neighbours"
    assert Support.nearest(3, planes=1).offsets[(0, 0)] == ((0, 1), (1, 0), (1, -1))
    assert Support.nearest(3, planes=1, kind="causal").offsets[(0, 0)] == ((-1, 0), (0, -1), (-1, -1))


def test_serialization_and_equality():
    s = Support.hierarchical(2, planes=3)
    assert Support.from_dict(s.to_dict()) == s
    assert Support.from_json(s.to_json()) == s
    assert hash(Support.from_json(s.to_json())) == hash(s)
    assert s != Support.hierarchical(1, planes=3)
    assert "planes=3" in repr(s)
    assert s.terms[0][:2] == (0, 0)
    with pytest.raises(ValueError, match="not a serialized"):
        Support.from_dict({"planes": 1})


def test_from_correlation_finds_the_structure():
    # A field correlated along columns only (lag (0, 1)) plus noise: the top offset must be (0, ±1).
    g = torch.Generator().manual_seed(0)
    e = torch.randn(1, 1, 128, 128, generator=g, dtype=torch.float64)
    x = e + 0.9 * torch.roll(e, 1, dims=-1) + 0.8 * torch.roll(e, 2, dims=-1)
    s = Support.from_correlation(x, budget=2, kind="half")
    assert s.offsets[(0, 0)] == ((0, 1), (0, 2))
    # Plane 1 is plane 0 shifted down one row: plane 0 at r equals plane 1 at r + (1, 0).
    s3 = Support.from_correlation(torch.cat([x, x.roll(1, -2)], 1), budget=1, kind="half")
    assert s3.offsets[(0, 1)] == ((1, 0),)
    thr = Support.from_correlation(x, budget=10, kind="half", threshold=0.3)
    assert set(thr.offsets[(0, 0)]) == {(0, 1), (0, 2)}


def test_bad_supports():
    with pytest.raises(ValueError, match="on itself"):
        Support({(0, 0): [(0, 0)]})
    with pytest.raises(ValueError, match="duplicate"):
        Support({(0, 0): [(0, 1), (0, 1)]})
    with pytest.raises(ValueError, match="order"):
        Support.hierarchical(0)
    with pytest.raises(TypeError, match="mapping"):
        Support([(0, 1)])
    with pytest.raises(ValueError, match="instantaneous"):
        Support.nearest(3, instantaneous="upper")
    with pytest.raises(ValueError, match="kind"):
        Support.nearest(3, kind="sideways")
    with pytest.raises(ValueError, match="non-zero variance"):
        Support.from_correlation(torch.ones(1, 1, 16, 16))


def test_select_support_takes_the_spectrum_given():
    from torchbtf.models.spectral import periodic_component
    from torchbtf.support import select_support
    from torchbtf.textures import real_texture

    x = real_texture("brick", "native", 64, dtype=torch.float64)
    z = periodic_component(x - x.mean((-2, -1), keepdim=True))
    a = select_support(z, planes=1, periodize=False, max_bytes=1300)
    b = select_support(z, planes=1, periodize=False, max_bytes=1300, spectrum=torch.fft.rfft2(z))
    assert a == b and a.num_terms > 4
    with pytest.raises(ValueError, match="rfft2 of the periodic planes"):
        select_support(z, planes=1, periodize=False, spectrum=torch.fft.rfft2(z)[..., :-1])
    with pytest.raises(ValueError, match="periodize=False"):
        select_support(z, planes=1, spectrum=torch.fft.rfft2(z))
