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


def test_each_independent_band_has_the_training_band_variance():
    # Averaged over 6 draws (low-pass bands vary a lot from draw to draw), every level's
    # synthesized variance is within a factor 2 of the training band's, per channel.
    from torchbtf.pyramid import laplacian_pyramid

    x = builtin_texture(size=128, dtype=torch.float64)
    m = MultiscaleModel(levels=3, factor="sar", stabilize=True, mode="independent")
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


# ---------------------------------------------------------------- coherent mode
import math

from torchbtf import BTFSAR, Support
from torchbtf.multiscale import coherent_spectral_density, select_crossover


def _gaussian_field(n, seed, f0=1 / 32, channels=1):
    """A Gaussian field with long-range correlation: density ∝ (f² + f0²)^-1.5 (an independent generator)."""
    fy = torch.fft.fftfreq(n, dtype=torch.float64)[:, None]
    fx = torch.fft.rfftfreq(n, dtype=torch.float64)[None]
    S = 1 / (fy ** 2 + fx ** 2 + f0 ** 2) ** 1.5
    S = S / S.mean()
    w = torch.randn(1, channels, n, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return 0.5 + 0.05 * torch.fft.irfft2(torch.fft.rfft2(w) * S.sqrt(), s=(n, n))


def _octaves(Q, n):
    """Mean power [dB] of a half-plane ``(n, n//2+1)`` power array per octave (f in (hi/2, hi])."""
    fy = torch.fft.fftfreq(n, dtype=torch.float64)[:, None]
    fx = torch.fft.rfftfreq(n, dtype=torch.float64)[None]
    f = torch.sqrt(fy ** 2 + fx ** 2)
    wc = torch.full((n // 2 + 1,), 2.0, dtype=torch.float64)
    wc[0] = wc[-1] = 1
    out, hi = [], 0.5
    while hi > 2 / n:
        m = ((f > hi / 2) & (f <= hi)).double() * wc
        out.append(10 * math.log10(float((Q * m).sum() / m.sum())))
        hi /= 2
    return torch.tensor(out)


def _mean_periodogram(m, p, n, draws):
    acc = 0
    for s in range(draws):
        y = m.sample(p, (n, n), generator=torch.Generator().manual_seed(s))
        acc = acc + (torch.fft.rfft2(y - y.mean((-2, -1), keepdim=True)).abs() ** 2).sum(1)[0] / (n * n)
    return acc / draws


def test_independent_levels_lose_power_coherent_levels_keep_it():
    # The paper's variant adds the powers of correlated, overlapping bands: it loses > 2 dB in
    # an octave of a long-range Gaussian field. The coherent blend (crossover 1/8, fixed) keeps
    # every octave but the lowest (few frequencies, one exemplar) within 2 dB of the exemplar
    # uncalibrated, and every octave within 1 dB with the per-octave calibration.
    n = 128
    x = _gaussian_field(n, 0)
    ex = _octaves((torch.fft.rfft2(x - x.mean()).abs() ** 2)[0, 0] / (n * n), n)
    sup = Support.nearest(10, planes=1)
    ind = MultiscaleModel(levels=3, support=sup, stabilize=True, mode="independent")
    lost = _octaves(_mean_periodogram(ind, ind.fit(x), n, 8), n) - ex
    assert float(lost.min()) < -2.0, lost
    unc = MultiscaleModel(levels=3, support=sup, stabilize=True, crossover=0.125, calibrate=False)
    q = unc.fit(x)
    assert q.gains is None
    dens = _octaves(coherent_spectral_density(q.levels, (n, n), q.crossover)[0, 0, 0].real, n) - ex
    assert float(dens[:-1].abs().max()) < 2.0, dens
    coh = MultiscaleModel(levels=3, support=sup, stabilize=True, crossover=0.125)
    p = coh.fit(x)
    dens = _octaves(coherent_spectral_density(p.levels, (n, n), p.crossover, p.gains)[0, 0, 0].real, n) - ex
    assert float(dens.abs().max()) < 1.0, dens
    # The synthesis draws the density it claims (8 draws: within 1 dB per octave).
    drawn = _octaves(_mean_periodogram(coh, p, n, 8), n) - ex
    assert float((drawn - dens)[:-1].abs().max()) < 1.0, (drawn, dens)


def test_crossover_zero_is_the_single_level_model():
    x = _gaussian_field(64, 1, channels=3)
    sup = Support.nearest(10, planes=3)
    p = MultiscaleModel(levels=3, support=sup, stabilize=True, crossover=0.0, calibrate=False).fit(x)
    single = MultiscaleModel(levels=1, support=sup, stabilize=True, mode="independent").fit(x).levels[0]
    assert torch.allclose(p.levels[0].coef, single.coef)
    S = coherent_spectral_density(p.levels, (48, 40), p.crossover)
    ref = single.spectral_density((48, 40))
    assert torch.allclose(S, ref, rtol=1e-8, atol=1e-12)


def test_selected_crossover_fits_a_long_range_field_better_than_one_level():
    # Large structure: at 256² the chosen blend is a better fit than crossover 0 (= levels=1).
    x = _gaussian_field(256, 2, f0=1 / 64)
    m = MultiscaleModel(levels=3, support=Support.nearest(10, planes=1), stabilize=True)
    p = m.fit(x)
    assert float(p.crossover[0]) > 0
    assert float(select_crossover(p.levels, x, candidates=(0.0,))) == 0.0


def test_coherent_sample_shapes_mean_and_skip_levels():
    x = builtin_texture(size=64)
    m = MultiscaleModel(levels=3, stabilize=True)
    assert m.mode == "coherent"
    p = m.fit(x)
    assert p.mode == "coherent" and p.crossover.shape == (1,)
    g = torch.Generator().manual_seed(0)
    y = m.sample(p, (70, 53), generator=g)
    assert y.shape == (1, 3, 70, 53) and y.dtype == torch.float32
    assert torch.allclose(y.mean((-2, -1)), x.mean((-2, -1)), atol=1e-5)
    assert m.sample(p, (70, 53), generator=g, skip_levels=2).shape == (1, 3, 18, 14)
    bands = m.sample_bands(p, (64, 64), generator=g)
    assert [tuple(b.shape[-2:]) for b in bands] == [(64, 64), (32, 32), (16, 16)]


def test_coherent_state_round_trip_and_old_files_are_independent():
    x = torch.cat([builtin_texture(size=32), builtin_texture(size=32).flip(-1)])
    for calibrate in (True, "octaves"):
        m = MultiscaleModel(levels=2, stabilize=True, calibrate=calibrate)
        p = m.fit(x)
        tensors, meta = p.to_state()
        q = MultiscaleParams.from_state(tensors, meta)
        assert q.mode == "coherent" and torch.equal(q.crossover, p.crossover) and torch.equal(q.scale, p.scale)
        if calibrate == "octaves":
            assert torch.equal(q.gains, p.gains)
            assert p.gains.shape[0] == 2 and torch.equal(p.select(1).gains, p.gains[1:])
        else:
            assert p.gains is None and q.gains is None
        assert torch.equal(p.select(1).crossover, p.crossover[1:])
        a = m.sample(p, (40, 40), generator=torch.Generator().manual_seed(3))
        b = m.sample(q, (40, 40), generator=torch.Generator().manual_seed(3))
        assert torch.equal(a, b)
    # A state written before the coherent mode (no "mode") loads as the paper's levels.
    old = MultiscaleModel(levels=2, stabilize=True, mode="independent").fit(x)
    t2, m2 = old.to_state()
    del m2["mode"]
    assert MultiscaleParams.from_state(t2, m2).mode == "independent"
    with pytest.raises(ValueError, match="crossover"):
        MultiscaleParams(p.levels, "sar", "coherent", None)


def test_btfsar_saves_and_loads_the_multiscale_mode(tmp_path):
    from torchbtf.data import sampling, synthetic_btf

    btf, _ = synthetic_btf(sampling=sampling.hemisphere([0, 45], [1, 4]), size=32, seed=0)
    for mode in ("coherent", "independent"):
        model = BTFSAR(n_clusters=3, levels=2, periodic=True, progress=False, multiscale=mode).fit(btf)
        path = model.save(tmp_path / f"{mode}.npz")
        back = BTFSAR.load(path)
        assert back.multiscale == mode and back.params.mode == mode
        a = model.synthesize_cluster(1, (40, 40), generator=torch.Generator().manual_seed(0))
        b = back.synthesize_cluster(1, (40, 40), generator=torch.Generator().manual_seed(0))
        assert torch.allclose(a, b, atol=1e-6)
    assert BTFSAR().multiscale == "coherent" and BTFSAR(factor="car").multiscale == "independent"
    with pytest.raises(ValueError, match="multiscale"):
        BTFSAR(factor="gmrf", multiscale="coherent")


def test_coherent_mode_needs_sar():
    with pytest.raises(ValueError, match="coherent"):
        MultiscaleModel(levels=2, factor="car", mode="coherent")
    with pytest.raises(ValueError, match="crossover"):
        MultiscaleModel(levels=2, crossover=0.4)
    assert MultiscaleModel(levels=2, factor="gmrf").mode == "independent"


def test_calibrated_octave_power_of_a_real_colour_texture():
    # calibrate="octaves" (with the levels' band factor before this default: gains, no Moisan
    # rounds): every octave of the synthesis (4 draws, summed over planes) within 1 dB
    # of the training photograph's (its periodic component) lifted by the crop's smooth part (the
    # per-plane variance calibration spreads what the periodic component lacks over every octave:
    # for this wood crop 5.5 dB); the plain single level is off by more than 2 dB.
    from torchbtf.metrics import _periodic_component

    x = builtin_texture(size=128, dtype=torch.float64)
    n = 128
    y = _periodic_component(x)
    ex = _octaves((torch.fft.rfft2(y - y.mean((-2, -1), keepdim=True)).abs() ** 2).sum(1)[0] / (n * n), n)
    coh = MultiscaleModel(levels=3, stabilize=True, calibrate="octaves", band_form="gains", band_moisan=False)
    got = _octaves(_mean_periodogram(coh, coh.fit(x), n, 4), n) - ex
    plain = MultiscaleModel(levels=1, stabilize=True, mode="independent")
    off = _octaves(_mean_periodogram(plain, plain.fit(x), n, 4), n) - ex
    lift = 10 * math.log10(float(x.var((-2, -1), correction=0).sum() / y.var((-2, -1), correction=0).sum()))
    assert float((got - lift).abs().max()) < 1.0, (got, lift)
    assert float(off.abs().max()) > 2.0, off


def test_plane_scale_calibrates_each_plane_of_a_blurred_photograph():
    """The coherent mode's per-plane amplitudes make every plane's variance at the training size
    the crop's, exactly (the octave gains alone match the periodic component summed over planes:
    down to 0.42x the std of a blurred crop with a strong smooth part); 16 draws within 5 %
    (coffee's filter is exact too, but its power sits in so few low frequencies that 16 draws of a
    64² crop spread by 10 %: not used for the draws)."""
    from torchbtf.models.spectral import half_weights
    from torchbtf.textures import real_texture

    for name in ("coffee", "chelsea", "hubble_deep_field"):
        x = real_texture(name, "blur", 64)
        m = MultiscaleModel(levels=3, stabilize=True)
        p = m.fit(x)
        assert p.scale.shape == (1, 3)
        F = m.filter(p, (64, 64)).to(torch.complex128)
        P = (F.abs() ** 2).sum(2) * half_weights(64, F.device)
        P[..., 0, 0] = 0
        torch.testing.assert_close(P.sum((-2, -1)) / 64 ** 2, x.var((-2, -1), correction=0), rtol=1e-5, atol=0)
        if name == "coffee":
            continue
        ys = torch.cat([m.sample(p, (64, 64), generator=torch.Generator().manual_seed(s)) for s in range(16)])
        ratio = ys.std((-2, -1)).mean(0) / x.std((-2, -1))[0]
        torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=0.05, rtol=0)
    tensors, meta = p.to_state()
    q = MultiscaleParams.from_state(tensors, meta)
    assert torch.equal(q.scale, p.scale) and torch.equal(p.select(0).scale, p.scale)
    del tensors["scale"]  # a file written before the per-plane calibration
    assert MultiscaleParams.from_state(tensors, meta).scale is None
    with pytest.raises(ValueError, match="scale"):
        MultiscaleParams(p.levels, "sar", "coherent", p.crossover, p.gains, -p.scale)


def test_diagonal_and_trace_densities_are_those_of_the_full_density():
    """The cheap paths (diagonal only, trace only) against the full blended C × C density."""
    from torchbtf.multiscale import _grid, _level_densities

    x = builtin_texture(size=48).repeat(2, 1, 1, 1)
    x[1] = x[1].flip(-1).roll(7, -2)
    p = MultiscaleModel(levels=3, stabilize=True).fit(x)
    S = coherent_spectral_density(p.levels, (40, 36), p.crossover, p.gains)
    D = coherent_spectral_density(p.levels, (40, 36), p.crossover, p.gains, diagonal=True)
    assert D.shape == (2, 3, 40, 19) and not D.is_complex()
    assert torch.allclose(D, torch.diagonal(S, dim1=1, dim2=2).real.permute(0, 3, 1, 2), rtol=1e-10, atol=0)
    grid = _grid((40, 36), torch.device("cpu"))
    for full, tr in zip(_level_densities(p.levels, (40, 36), grid), _level_densities(p.levels, (40, 36), grid, trace=True)):
        assert torch.allclose(tr, torch.diagonal(full, dim1=1, dim2=2).real.sum(-1), rtol=1e-10, atol=0)


def _spec_db(model, p, x, seeds=4):
    from torchbtf import metrics

    n = x.shape[-1]
    return sum(float(metrics.texture_distance(model.sample(p, (n, n), generator=torch.Generator().manual_seed(s))
                                              .clamp(0, 1), x)["spectrum_db"].mean()) for s in range(seeds)) / seeds


@pytest.mark.parametrize("name", ["coffee", "immunohistochemistry"])
def test_default_coherent_model_is_as_good_as_the_single_sar_on_real_colour_crops(name):
    # The finest level is the single SAR (colour matrix band factor) and the crossover is chosen
    # after the exact per-plane scale: the same 4 seeds' spectrum distance as the single SAR's
    # within 0.15 dB; the previous default (per-component gains on every level, octave gains)
    # was 0.5 dB or more worse (measured 6.40 / 2.21 dB against 2.56 / 0.72).
    from torchbtf.textures import real_texture

    x = real_texture(name, "native", 96, dtype=torch.float32)
    single = MultiscaleModel(levels=1, stabilize=True, mode="independent")
    ref = _spec_db(single, single.fit(x), x)
    coh = MultiscaleModel(levels=3, stabilize=True)
    p = coh.fit(x)
    assert p.gains is None and p.scale is not None
    got = _spec_db(coh, p, x)
    old = MultiscaleModel(levels=3, stabilize=True, calibrate="octaves", band_form="gains", band_moisan=False)
    before = _spec_db(old, old.fit(x), x)
    assert got < ref + 0.15 and before > ref + 0.5, (got, ref, before)


def test_crossover_choice_avoids_variance_in_a_handful_of_frequencies():
    # coffee blur: every candidate's density puts some plane's variance in fewer than
    # BAND_MIN_SPREAD (15) effective frequencies (6.7-12.0); the choice is then the most spread one
    # (a draw's std scatters by about 1 / (2 sqrt(n))), not the best ring fit. (brick upsample2,
    # the case before the blend compared the tiles' Moisan spectra, now has its best fit most spread.)
    from torchbtf.models.spectral import half_weights
    from torchbtf.multiscale import CROSSOVERS, fit_blend_scaled
    from torchbtf.textures import real_texture

    x = real_texture("coffee", "blur", 96, dtype=torch.float32)
    p = MultiscaleModel(levels=3, stabilize=True).fit(x)

    def spread(c):
        d = coherent_spectral_density(p.levels, (96, 96), torch.tensor([c], dtype=torch.float64), diagonal=True)
        d = d * half_weights(96, d.device)
        d[..., 0, 0] = 0
        return float((d.sum((-2, -1)) ** 2 / (d * d).sum((-2, -1))).min())

    spreads = {c: spread(c) for c in CROSSOVERS}
    assert max(spreads.values()) < 15
    assert spreads[float(p.crossover[0])] == max(spreads.values())
    c0, a0 = fit_blend_scaled(p.levels, x, min_spread=0.0)
    # Unguarded, the best ring fit: another, less spread candidate.
    assert float(c0[0]) != float(p.crossover[0]) and spreads[float(c0[0])] < spreads[float(p.crossover[0])], spreads
    assert a0.shape == p.scale.shape


def test_a_colour_three_level_model_stays_within_4_kb():
    # float32 params plus the supports' JSON (models.base.state_nbytes, as benchmarks/real_textures.py): the
    # coarser levels' supports within multiscale.COARSE_OPTIONS' 800 B bound a colour model to
    # 4092 B; this crop's is 3991 B, the largest measured (benchmarks/real_textures.py, 96² and 192²).
    from torchbtf.models.base import state_nbytes
    from torchbtf.textures import real_texture

    x = real_texture("hubble_deep_field", "jpeg", 96, dtype=torch.float32)
    p = MultiscaleModel(levels=3, stabilize=True).fit(x)
    n = state_nbytes(p)
    assert 3900 < n <= 4096, n  # (3900: the crop still takes the largest supports)


@pytest.mark.parametrize("name", ["grass", "immunohistochemistry"])
def test_crossover_choice_compares_the_tiles_moisan_spectra(name, monkeypatch):
    # The finest level fits its tiles' Moisan spectrum (the band fits' rounds), not the crop's
    # periodogram: the blend's candidates are compared through the same view
    # (multiscale.BLEND_MOISAN, spectral.moisan_torus_density), or the crossover that the density
    # alone prefers wins. Measured on blurred 64² crops, 8 draws: spectrum distance grass 1.45 ->
    # 1.07 dB, immunohistochemistry 1.25 -> 1.05 (both: crossover 1/16 -> the finest level alone).
    from torchbtf import multiscale
    from torchbtf.metrics import power_spectrum_distance
    from torchbtf.textures import real_texture

    x = real_texture(name, "blur", 64, dtype=torch.float64)
    dist = {}
    for on in (False, True):
        monkeypatch.setattr(multiscale, "BLEND_MOISAN", on)
        m = MultiscaleModel(levels=3, stabilize=True)
        p = m.fit(x)
        ys = torch.cat([m.sample(p, (64, 64), generator=torch.Generator().manual_seed(s)) for s in range(8)])
        dist[on] = float(power_spectrum_distance(ys.clamp(0, 1), x.expand_as(ys)).mean())
    assert dist[True] < dist[False] - 0.15, dist
