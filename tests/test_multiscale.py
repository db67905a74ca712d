import pytest
import torch

from torchbtf import MultiscaleModel, MultiscaleParams
from torchbtf.models import params_from_state  # noqa: F401
from torchbtf.textures import builtin_texture


def test_fit_sample_shapes_and_skip_levels():
    x = builtin_texture(size=64)
    m = MultiscaleModel(levels=3, factor="sar", stabilize=True)
    p = m.fit(x)
    assert len(p.levels) == 3 and p.batch_size == 1
    assert [tuple(q.mean.shape) for q in p.levels] == [(1, 3)] * 3
    g = torch.Generator().manual_seed(0)
    full = m.sample(p, (100, 75), generator=g)
    assert full.shape == (1, 3, 100, 75)
    half = m.sample(p, (100, 75), generator=g, skip_levels=1)
    assert half.shape == (1, 3, 50, 38)
    # The Gaussian residual carries the mean colour; every level keeps it.
    assert torch.allclose(full.mean((-2, -1)), x.mean((-2, -1)), atol=0.02)
    assert torch.allclose(half.mean((-2, -1)), x.mean((-2, -1)), atol=0.02)
    with pytest.raises(ValueError, match="skip_levels"):
        m.sample(p, (64, 64), skip_levels=3)


def test_each_synthesized_band_has_the_training_band_variance():
    # Averaged over 6 draws (low-pass bands vary a lot from draw to draw), every level's
    # synthesized variance is within a factor 2 of the training band's, per channel.
    from torchbtf.pyramid import laplacian_pyramid

    x = builtin_texture(size=128, dtype=torch.float64)
    m = MultiscaleModel(levels=3, factor="sar", stabilize=True)
    p = m.fit(x)
    train = [b.var(dim=(-2, -1)) for b in laplacian_pyramid(x, 3)]
    draws = [m.sample_bands(p, (128, 128), generator=torch.Generator().manual_seed(s)) for s in range(6)]
    for k in range(3):
        var = torch.stack([d[k].var(dim=(-2, -1)) for d in draws]).mean(0)
        ratio = var / train[k]
        assert float(ratio.min()) > 0.5 and float(ratio.max()) < 2.0, (k, ratio)


def test_state_round_trip_and_batching():
    x = torch.cat([builtin_texture(size=32), builtin_texture(size=32).flip(-1)])
    m = MultiscaleModel(levels=2, factor="sar", stabilize=True)
    p = m.fit(x)
    tensors, meta = p.to_state()
    q = MultiscaleParams.from_state(tensors, meta)
    assert all(torch.equal(a.coef, b.coef) for a, b in zip(p.levels, q.levels))
    assert p.select(1).batch_size == 1
    assert torch.equal(p.select(1).levels[0].coef[0], p.levels[0].coef[1])


@pytest.mark.parametrize("factor", ["car", "gmrf"])
def test_other_factor_models(factor):
    x = builtin_texture(size=32)
    m = MultiscaleModel(levels=2, factor=factor, stabilize=True)
    y = m.sample(m.fit(x), (40, 40), generator=torch.Generator().manual_seed(0))
    assert y.shape == (1, 3, 40, 40) and torch.isfinite(y).all()


def test_bad_levels():
    with pytest.raises(ValueError, match="levels"):
        MultiscaleModel(levels=0)
    with pytest.raises(ValueError, match="unknown factor model"):
        MultiscaleModel(levels=2, factor="nope")
