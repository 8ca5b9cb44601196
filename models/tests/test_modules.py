"""Reference modules: generator tiling, exportable ops, renderer conventions, losses."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mattransfer.bundle import losses, ops
from mattransfer.bundle.generator import Generator, GeneratorConfig
from mattransfer.bundle.render import Light, render


def neighbour_stats(img: torch.Tensor) -> tuple[float, float]:
    """Mean |difference| across the wrap-around seams of a 2x2 tiling vs between interior neighbours."""
    tiled = torch.cat([torch.cat([img, img], -1)] * 2, -2)
    h = img.shape[-1]
    dx = (tiled[..., :, 1:] - tiled[..., :, :-1]).abs()
    seam = torch.cat([dx[..., :, h - 1], (tiled[..., h, :] - tiled[..., h - 1, :]).abs()], -1).mean()
    interior = dx[..., :, : h - 1].mean()
    return float(seam), float(interior)


def column_differences(img: torch.Tensor) -> torch.Tensor:
    """Mean |difference| between each pair of neighbouring columns of a 2x2 tiling; the pair
    (last column, first column) is the wrap-around seam, at index w - 1."""
    tiled = torch.cat([img, img], -1)
    return (tiled[..., :, 1:] - tiled[..., :, :-1]).abs().mean(dim=(0, 1, 2))[: img.shape[-1]]


@pytest.mark.parametrize("fourier", [0, 8])
def test_generator_output_tiles(fourier):
    """In a 2x2 tiling the wrap-around neighbour pairs look like interior pairs. Upsampling gives
    neighbour pairs a phase (period 2**blocks), so the seam is compared with interior pairs of
    the same phase. With periodic features too (random weights in a fresh generator)."""
    torch.manual_seed(0)
    cfg = GeneratorConfig(resolution=64, style_dim=64, channel_base=2048, channel_max=64, fourier_freqs=fourier)
    g = Generator(cfg)
    if fourier:
        assert g.convs[3].conv.weight.shape[2] == 64 + 4 * 7 and g.convs[7].conv.weight.shape[2] == cfg.channels(64)
    period = 2 ** cfg.n_blocks
    seams, interiors = [], []
    for seed in range(8):
        torch.manual_seed(seed)
        maps = g(torch.randn(1, 64))
        for img in (maps, maps.transpose(-1, -2)):  # columns, then rows
            d = column_differences(img)
            seams.append(float(d[-1]))
            interiors.append(float(d[period - 1 : -1 : period].mean()))
    ratio = sum(seams) / sum(interiors)
    assert 0.75 < ratio < 1.33, ratio


@pytest.mark.parametrize("fourier", [0, 4])
def test_batched_generator_equals_the_exported_batch1_path(fourier):
    """Training batches take the input-scaling modulated conv; the optimisation and the export
    take the batch-1 weight-demodulation path. Same function, in value and in gradient."""
    torch.manual_seed(0)
    g = Generator(GeneratorConfig(resolution=32, style_dim=32, n_mlp=2, channel_base=512, channel_max=32,
                                  fourier_freqs=fourier)).double()
    w = torch.randn(3, g.n_latent, g.style_dim, dtype=torch.float64, requires_grad=True)
    noises = [torch.randn(3, *s[1:], dtype=torch.float64) for s in g.noise_shapes]
    batched = g.synthesize(w, noises)
    single = torch.cat([g.synthesize(w[i:i + 1], [n[i:i + 1] for n in noises]) for i in range(3)])
    assert torch.allclose(batched, single, rtol=1e-10, atol=1e-12)
    (gb,) = torch.autograd.grad(batched.pow(2).sum(), w)
    (gs,) = torch.autograd.grad(single.pow(2).sum(), w)
    assert torch.allclose(gb, gs, rtol=1e-9, atol=1e-12)


def test_fourier_state_starts_as_the_generator_without_features():
    """Zero weights for the new input channels: the same function, so a trained prior continues as
    itself. Once the weights move, the features shape the output; they are periodic over the tile."""
    from mattransfer.bundle.generator import fourier_features, fourier_state

    torch.manual_seed(0)
    cfg = GeneratorConfig(resolution=32, style_dim=32, n_mlp=2, channel_base=512, channel_max=32)
    fcfg = GeneratorConfig(**{**cfg.to_dict(), "fourier_freqs": 6})
    assert "fourier_freqs" not in cfg.to_dict() and fcfg.to_dict()["fourier_freqs"] == 6
    g, gf = Generator(cfg).double().eval(), Generator(fcfg).double().eval()
    state = fourier_state(g.state_dict(), fcfg)
    gf.load_state_dict(state)
    assert set(state) == set(g.state_dict())  # the feature buffers are not checkpoint keys
    w = torch.randn(2, g.n_latent, 32, dtype=torch.float64)
    noises = [torch.randn(2, *s[1:], dtype=torch.float64) for s in g.noise_shapes]
    with torch.no_grad():
        # Not bit-equal: the equalised-lr scale of the wider conv moves demodulation's 1e-8 epsilon.
        torch.testing.assert_close(gf.synthesize(w, noises), g.synthesize(w, noises), rtol=1e-6, atol=1e-7)
        gf.convs[3].conv.weight[:, :, 32:] = torch.randn_like(gf.convs[3].conv.weight[:, :, 32:])
        assert (gf.synthesize(w, noises) - g.synthesize(w, noises)).abs().max() > 1e-2
    with pytest.raises(ValueError, match="already"):
        fourier_state(state, fcfg)
    f = fourier_features(16, 7)
    assert f.shape == (1, 28, 16, 16)
    # k = 1 has a period of the tile: its x-sine is 0 at x = 0 and 1 at x = res / 4.
    assert abs(float(f[0, 0, 3, 0])) < 1e-6 and abs(float(f[0, 0, 5, 4]) - 1) < 1e-6
    assert torch.equal(f[0, :14, 0], f[0, :14, 9]) and torch.equal(f[0, 14:, :, 0], f[0, 14:, :, 11])


def test_diagonal_features_hold_the_running_bond_and_grow_a_trained_state():
    """Diagonal features: cos(kx*x) * cos(ky*y), the fundamental of a running bond (ncols across,
    every other row shifted, so a period of two rows), is half the sum of two of them; the buffers
    tile; a state with axis features only grows them with the same function."""
    from mattransfer.bundle.generator import fourier_features, fourier_state

    res, n_axis, n_diag = 16, 3, 5
    f = fourier_features(res, n_axis, n_diag).double()
    assert f.shape == (1, 4 * n_axis + 4 * n_diag ** 2, res, res)
    d = f[0, 4 * n_axis:].reshape(4, n_diag, n_diag, res, res)  # (sin+, cos+, sin-, cos-), kx, ky
    t = torch.arange(res, dtype=torch.float64) / res
    kx, ky = 4, 2  # 4 bricks per row, 4 rows of 4 px (a period of two rows)
    product = torch.cos(2 * math.pi * ky * t)[:, None] * torch.cos(2 * math.pi * kx * t)[None, :]
    torch.testing.assert_close(0.5 * (d[1, kx - 1, ky - 1] + d[3, kx - 1, ky - 1]), product, rtol=0, atol=1e-6)
    # The next row is this row shifted by half a brick (2 px): the running bond.
    torch.testing.assert_close(product.roll(4, 0), product.roll(2, 1), rtol=0, atol=1e-12)
    seam, interior = neighbour_stats(f[:, 4 * n_axis:])
    assert seam / interior < 1.05  # the diagonal features tile

    cfg = GeneratorConfig(resolution=32, style_dim=32, n_mlp=2, channel_base=512, channel_max=32,
                          fourier_freqs=4)
    dcfg = GeneratorConfig(**{**cfg.to_dict(), "fourier_diag": 5, "fourier_diag_max_res": 16})
    assert "fourier_diag" not in cfg.to_dict() and dcfg.to_dict()["fourier_diag"] == 5
    # 8 px: frequencies below Nyquist only (3); 16 px: all 5; 32 px: axis features only.
    assert [dcfg.fourier_channels(r) for r in (8, 16, 32)] == [12 + 36, 16 + 100, 16]
    torch.manual_seed(0)
    g, gd = Generator(cfg).double().eval(), Generator(dcfg).double().eval()
    state = fourier_state(g.state_dict(), dcfg)
    gd.load_state_dict(state)
    w = torch.randn(2, g.n_latent, 32, dtype=torch.float64)
    noises = [torch.randn(2, *s[1:], dtype=torch.float64) for s in g.noise_shapes]
    with torch.no_grad():
        torch.testing.assert_close(gd.synthesize(w, noises), g.synthesize(w, noises), rtol=1e-6, atol=1e-7)
        # The axis-feature weights are kept, in place: only the columns after them are new.
        assert torch.equal(gd.convs[3].conv.weight[:, :, :32 + 16], g.convs[3].conv.weight)
        gd.convs[3].conv.weight[:, :, 32 + 16:] = torch.randn_like(gd.convs[3].conv.weight[:, :, 32 + 16:])
        out = gd.synthesize(w, noises)
        assert (out - g.synthesize(w, noises)).abs().max() > 1e-2
        seam, interior = neighbour_stats(out)
        assert seam / interior < 1.5
    assert gd.feature_styles(w).shape == (2, 48 + 116 + 16)
    with pytest.raises(ValueError, match="already"):
        fourier_state(state, dcfg)


def test_zero_padding_would_break_tiling():
    """The statistic above does detect seams: a non-periodic image fails it."""
    x = torch.linspace(0, 1, 64)
    img = (x[None, :] + x[:, None]).expand(1, 3, 64, 64)
    seam, interior = neighbour_stats(img)
    assert seam / interior > 10


def test_exportable_conv_matches_native():
    x = torch.randn(2, 3, 9, 9, dtype=torch.float64, requires_grad=True)
    w = torch.randn(4, 3, 3, 3, dtype=torch.float64, requires_grad=True)
    gy = torch.randn(2, 4, 7, 7, dtype=torch.float64)
    a = torch.autograd.grad((ops.conv2d(x, w) * gy).sum(), (x, w))
    b = torch.autograd.grad((F.conv2d(x, w) * gy).sum(), (x, w))
    for u, v in zip(a, b):
        assert torch.allclose(u, v, atol=1e-12)


@pytest.mark.parametrize("size,p", [(6, 1), (4, 1), (3, 1), (2, 1), (1, 1), (5, 2), (3, 2)])
def test_exportable_backwards_match_native(size, p):
    """Circular pad, 2x2 max pool, roll and the conv weight gradient: the hand-written backward
    passes against autograd's own, float64."""
    x = torch.randn(2, 3, size, size, dtype=torch.float64, requires_grad=True)
    g = torch.randn(2, 3, size + 2 * p, size + 2 * p, dtype=torch.float64)
    a = torch.autograd.grad((ops.circular_pad(x, p) * g).sum(), x)[0]
    b = torch.autograd.grad((F.pad(x, (p, p, p, p), mode="circular") * g).sum(), x)[0]
    assert torch.allclose(a, b, atol=1e-12)
    for dim, shift in ((-1, 1), (-2, -1)):
        a = torch.autograd.grad((ops.roll1(x, shift, dim) * x.detach()).sum(), x)[0]
        b = torch.autograd.grad((torch.roll(x, shift, dims=dim) * x.detach()).sum(), x)[0]
        assert torch.allclose(a, b, atol=1e-12)
    if size % 2 == 0:
        gy = torch.randn(2, 3, size // 2, size // 2, dtype=torch.float64)
        a = torch.autograd.grad((ops.maxpool2x2(x) * gy).sum(), x)[0]
        b = torch.autograd.grad((F.max_pool2d(x, 2) * gy).sum(), x)[0]
        assert torch.allclose(a, b, atol=1e-12)
    w = torch.randn(4, 3, 2 * p + 1, 2 * p + 1, dtype=torch.float64)
    xp = F.pad(x.detach(), (p, p, p, p))
    gy = torch.randn(2, 4, size, size, dtype=torch.float64)
    wl = w.clone().requires_grad_(True)
    want = torch.autograd.grad((F.conv2d(xp, wl) * gy).sum(), wl)[0]
    assert torch.allclose(ops.weight_grad(xp, gy, 2 * p + 1, 2 * p + 1), want, atol=1e-10)


def test_circular_ops_match_torch():
    x = torch.randn(1, 2, 6, 6)
    assert torch.equal(ops.circular_pad(x, 1), F.pad(x, (1, 1, 1, 1), mode="circular"))
    up = ops.upsample2x_circular(x)
    padded = F.pad(x, (1, 1, 1, 1), mode="circular")
    ref = F.interpolate(padded, scale_factor=2, mode="bilinear", align_corners=False)[..., 2:-2, 2:-2]
    assert torch.allclose(up, ref, atol=1e-6)
    assert torch.equal(ops.maxpool2x2(x), F.max_pool2d(x, 2))


def test_render_conventions():
    res = 16
    maps = torch.zeros(1, 9, res, res)
    maps[:, 0:3] = 0.0  # albedo 0.5
    maps[:, 5] = 0.0  # roughness 0.5
    maps[:, 6:9] = -0.92  # specular 0.04
    img = render(maps, Light.preset("point"))
    assert img.shape == (1, 3, res, res) and 0 < img.min() and img.max() <= 1
    # Flat material under a centred point light: symmetric, brightest in the centre.
    assert torch.allclose(img, img.flip(-1), atol=1e-5) and torch.allclose(img, img.flip(-2), atol=1e-5)
    assert img[0, 0, res // 2, res // 2] > img[0, 0, 0, 0]
    d = render(maps, Light.preset("dir"))
    assert torch.allclose(d, d.flip(-1), atol=1e-5)
    # Normal tilted towards +x (OpenGL x right): the right side faces the light less than the left... check via sign.
    tilt = maps.clone()
    tilt[:, 3] = 0.3
    t = render(tilt, Light.preset("point"))
    assert t[0, 0, res // 2, 0] > t[0, 0, res // 2, -1]


def test_sliced_wasserstein_zero_for_same_distribution():
    feat = torch.randn(1, 4, 8, 8)
    idx = torch.arange(64).view(1, 64)
    dirs = F.normalize(torch.randn(4, 4), dim=0)
    tgt = torch.sort(losses.project(losses.gather_rules(feat, idx), dirs), -1).values
    assert float(losses.sliced_wasserstein(feat, idx, tgt, dirs, torch.ones(1))) < 1e-6
    # A permutation of positions changes nothing (it is a distribution loss).
    perm = torch.randperm(64).view(1, 64)
    assert float(losses.sliced_wasserstein(feat, perm, tgt, dirs, torch.ones(1))) < 1e-6
    assert float(losses.sliced_cramer(feat, idx, tgt, dirs, torch.ones(1))) < 1e-3
    shifted = tgt + 1.0
    assert abs(float(losses.sliced_wasserstein(feat, idx, shifted, dirs, torch.ones(1))) - 1.0) < 1e-5


def test_rule_weights_skip_empty_rules():
    feat = torch.randn(1, 4, 4, 4)
    idx = torch.zeros(2, 16, dtype=torch.int64)
    tgt = torch.zeros(2, 4, 16)
    dirs = torch.eye(4)
    w = torch.tensor([1.0, 0.0])
    a = losses.sliced_wasserstein(feat, idx, tgt, dirs, w)
    tgt2 = tgt.clone()
    tgt2[1] = 100.0
    assert torch.equal(a, losses.sliced_wasserstein(feat, idx, tgt2, dirs, w))
    assert float(losses.sliced_wasserstein(feat, idx, tgt, dirs, torch.zeros(2))) == 0.0


def test_mean_latent_is_deterministic():
    g = Generator(GeneratorConfig(resolution=8, style_dim=16, channel_base=256, channel_max=16))
    assert torch.equal(g.mean_latent(100, seed=1), g.mean_latent(100, seed=1))
    assert math.isfinite(float(g.mean_latent(100).sum()))
