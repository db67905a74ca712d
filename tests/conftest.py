import os

import pytest
import torch

# Two-core machines: one intra-op thread per test process avoids oversubscription.
torch.set_num_threads(int(os.environ.get("TORCHBTF_TEST_THREADS", "1")))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def _moisan_ring_gap(ys: torch.Tensor, x: torch.Tensor) -> float:
    """Mean |dB| gap over rings 8-16 (the band fits' rings) between the mean Moisan ring powers of
    the draws ``ys (n, C, H, W)`` and those of the crop ``x (1, C, H, W)``, over planes."""
    from torchbtf.models import sar
    from torchbtf.models.spectral import periodic_component

    H, W = x.shape[-2:]
    ti, tw = sar._ring_index(sar._radial_freq((H, W), x.device), W)

    def rings(z):
        P = torch.fft.rfft2(periodic_component(z - z.mean((-2, -1), keepdim=True))).abs() ** 2 / (H * W)
        return sar._ring_means(P.reshape(-1, H, W // 2 + 1), ti, tw)[0].reshape(*P.shape[:2], -1)

    return float((10 * torch.log10(rings(ys).mean(0, keepdim=True) / rings(x))).abs()[0, :, 8:16].mean())


@pytest.fixture
def moisan_ring_gap():
    """:func:`_moisan_ring_gap`: how far a model's tiles are from a crop's Moisan spectrum at the high rings."""
    return _moisan_ring_gap
