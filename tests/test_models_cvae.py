"""CVAE presets: the published network's size and FLOPs, shapes, label embedding, rebuild from JSON."""

import dataclasses
import json

import pytest
import torch

from cvampose.models.cvae import Cvae, build_cvae, count_parameters
from cvampose.models.flops import count_flops
from cvampose.models.presets import PRESETS, CvaeConfig


def _onehot(labels, L):
    return torch.nn.functional.one_hot(torch.as_tensor(labels), L).float()


@pytest.fixture(scope="module")
def paper():
    torch.manual_seed(0)
    return build_cvae("paper", 8).eval()


def test_paper_preset_size_flops_and_shapes(paper):
    n = count_parameters(paper)
    assert round(n / 1e5) == 942, n
    x = torch.rand(1, 3, 128, 128)
    y = _onehot([3], 8)
    enc = count_flops(paper.encoder, x, y)
    paper.decoder.phase_conv = False  # layer by layer, as published
    full = count_flops(paper, x, y)
    paper.decoder.phase_conv = True
    fast = count_flops(paper, x, y)
    assert round(enc / 1e8) == 331, enc
    assert round(full / 1e8) == 464, full
    # the low-resolution upsample conv needs 9/25 of the decoder conv multiply-adds for 5×5 kernels
    # (plus the per-call weight folding): 5.7 instead of 13.3 GFLOP for the decoder
    assert fast < enc + 0.45 * (full - enc)
    with torch.no_grad():
        recon, mu, logvar = paper(torch.rand(2, 3, 128, 128), _onehot([0, 7], 8))
    assert recon.shape == (2, 3, 128, 128)
    assert mu.shape == (2, 256) and logvar.shape == (2, 256)
    assert float(recon.min()) >= 0.0 and float(recon.max()) <= 1.0


def test_paper_preset_layout_as_published(paper):
    """Labels before each stage only (first conv of the stage), identity skip in stage 1 drops them."""
    enc = paper.encoder
    assert enc.stem.conv.in_channels == 3 + 8 and enc.stem.conv.stride == (2, 2)
    first = enc.stages[0].blocks[0]
    assert first.conv1.conv.in_channels == 128 + 8 and first.skip is None
    assert enc.stages[0].blocks[1].conv1.conv.in_channels == 128
    down = enc.stages[1].blocks[0]
    assert down.skip.in_channels == 128 + 8 and down.skip.stride == (2, 2) and down.skip.kernel_size == (1, 1)
    assert enc.dense.in_features == 8192 + 8 and enc.fc_mu.in_features == 1024 + 8
    dec = paper.decoder
    assert dec.dense1.in_features == 256 + 8 and dec.dense2.out_features == 512 * 16
    assert [c.conv.in_channels for c in dec.convs] == [520, 520, 264, 264]
    assert dec.out.in_channels == 136 and dec.out.out_channels == 3
    # conv → SiLU → BatchNorm: the BN of a ConvAct normalises post-activation values
    layer = enc.stem
    layer.train()
    out = layer(torch.randn(4, 11, 16, 16))
    assert torch.allclose(out.mean(dim=(0, 2, 3)), layer.bn.bias.detach(), atol=1e-5)
    layer.eval()


@pytest.mark.parametrize("preset", ["compact", "smoke"])
def test_forward_backward(preset):
    torch.manual_seed(0)
    m = build_cvae(preset, 3)
    s = m.config.input_size
    x = torch.rand(4, 3, s, s)
    y = _onehot([0, 1, 2, 1], 3)
    recon, mu, logvar = m(x, y)
    assert recon.shape == x.shape and mu.shape == (4, m.config.latent_dim)
    (recon.square().mean() + mu.square().mean() + logvar.square().mean()).backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_forward_backward_on_each_device_and_dtype(device, dtype):
    """The smoke preset trains on every device in fp32 and under bf16 autocast (as --bf16 does), with
    outputs close to the fp32 CPU ones."""
    torch.manual_seed(0)
    m = build_cvae("smoke", 3).eval()
    s = m.config.input_size
    x, y = torch.rand(4, 3, s, s), _onehot([0, 1, 2, 1], 3)
    with torch.no_grad():
        ref = m(x, y)
    m = m.to(device)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        recon, mu, logvar = m(x.to(device), y.to(device))
    tol = 1e-4 if dtype == torch.float32 else 0.1
    for got, want in zip((recon, mu, logvar), ref):
        assert got.device.type == device.type and torch.isfinite(got).all()
        assert (got.float().cpu() - want).abs().max() < tol
    m.train()
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        recon, mu, logvar = m(x.to(device), y.to(device))
        loss = recon.float().square().mean() + mu.float().square().mean()
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in m.parameters())


def test_compact_has_four_downsamplings_and_latent_256():
    c = build_cvae("compact", 8).config
    assert c.input_size == 64 and c.latent_dim == 256
    assert c.input_size // c.encoder_output_size >= 16


def test_train_mode_samples_eval_mode_is_deterministic():
    torch.manual_seed(0)
    m = build_cvae("smoke", 2)
    x, y = torch.rand(3, 3, 16, 16), _onehot([0, 1, 1], 2)
    m.eval()
    with torch.no_grad():
        r1, mu1, _ = m(x, y)
        r2, mu2, _ = m(x, y)
        assert torch.equal(r1, r2)
        assert torch.equal(r1, m.decode(mu1, y))
        m.train()
        torch.manual_seed(1)
        r3, _, _ = m(x, y)
    assert not torch.allclose(r3, r1)


@pytest.mark.parametrize("embedding", ["layerwise", "input"])
def test_output_depends_on_label(embedding):
    torch.manual_seed(0)
    m = build_cvae("smoke", 3, label_embedding=embedding).eval()
    x = torch.rand(2, 3, 16, 16)
    with torch.no_grad():
        ra, mua, _ = m(x, _onehot([0, 0], 3))
        rb, mub, _ = m(x, _onehot([2, 2], 3))
        zb = m.decode(mua, _onehot([2, 2], 3))
    assert not torch.allclose(mua, mub)
    assert not torch.allclose(ra, zb)  # the decoder alone depends on y too


def test_layerwise_vs_input_parameter_difference():
    """'input' keeps the label only at the stem and the decoder's first dense layer: the difference is
    exactly the weights that read label channels elsewhere."""
    L = 5
    lw = build_cvae("smoke", L)
    inp = build_cvae("smoke", L, label_embedding="input")
    c = lw.config
    k2 = c.kernel_size**2
    expected = 0
    cin = c.stem_channels
    for cout, stride in zip(c.stage_channels, c.stage_strides):
        expected += L * cout * k2  # first conv of the stage
        if stride != 1 or cin != cout:
            expected += L * cout  # its 1×1 skip sees the label channels too
        cin = cout
    expected += L * c.dense_dim + 2 * L * c.latent_dim  # encoder dense, mu, logvar
    expected += L * c.decoder_start_channels * c.decoder_start_size**2  # decoder dense 2
    expected += sum(L * co * k2 for co in c.decoder_channels) + L * 3 * k2
    assert count_parameters(lw) - count_parameters(inp) == expected
    assert inp.encoder.stem.conv.in_channels == 3 + L and inp.decoder.dense1.in_features == c.latent_dim + L


def test_rebuild_from_asdict_json():
    m = build_cvae("compact", 4, latent_dim=64)
    d = json.loads(json.dumps(dataclasses.asdict(m.config)))
    m2 = Cvae(d)
    assert m2.config == m.config
    s1, s2 = m.state_dict(), m2.state_dict()
    assert list(s1) == list(s2)
    assert all(s1[k].shape == s2[k].shape for k in s1)
    m2.load_state_dict(s1)
    m.eval(), m2.eval()
    x, y = torch.rand(2, 3, 64, 64), _onehot([1, 3], 4)
    with torch.no_grad():
        assert torch.equal(m(x, y)[0], m2(x, y)[0])


def test_unknown_override_and_bad_values_name_the_field():
    with pytest.raises(ValueError, match="latnt_dim"):
        build_cvae("smoke", 2, latnt_dim=4)
    with pytest.raises(ValueError, match="label_embedding"):
        build_cvae("smoke", 2, label_embedding="everywhere")
    with pytest.raises(ValueError, match="preset"):
        build_cvae("huge", 2)
    with pytest.raises(ValueError, match="input_size"):
        CvaeConfig(**{**PRESETS["smoke"], "num_labels": 2, "input_size": 18})
    with pytest.raises(ValueError, match="y"):
        build_cvae("smoke", 2)(torch.rand(1, 3, 16, 16), torch.ones(1, 3))


def test_channels_last_and_bf16_autocast():
    torch.manual_seed(0)
    m = build_cvae("smoke", 2).eval()
    x, y = torch.rand(2, 3, 16, 16), _onehot([0, 1], 2)
    with torch.no_grad():
        ref = m(x, y)[0]
        m_cl = m.to(memory_format=torch.channels_last)
        out = m_cl(x.to(memory_format=torch.channels_last), y)[0]
        assert torch.allclose(out, ref, atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            rb, mub, _ = m_cl(x.to(memory_format=torch.channels_last), y)
    assert rb.dtype == torch.bfloat16 and torch.isfinite(rb.float()).all()
    assert (rb.float() - ref).abs().max() < 0.1


@pytest.mark.parametrize("k", [3, 5, 7])
def test_low_resolution_upsample_conv_is_exact(k):
    """upsample_conv == conv(nearest ×2 upsample(x)), values and gradients, borders included."""
    from cvampose.models.cvae import upsample_conv

    torch.manual_seed(k)
    conv = torch.nn.Conv2d(5, 4, k, padding=k // 2).double()
    x = torch.randn(2, 5, 6, 7, dtype=torch.float64, requires_grad=True)
    ref = conv(torch.nn.functional.interpolate(x, scale_factor=2.0, mode="nearest"))
    out = upsample_conv(x, conv)
    assert out.shape == ref.shape == (2, 4, 12, 14)
    assert (out - ref).abs().max() < 1e-12
    g = torch.randn_like(ref)
    gx_ref, gw_ref = torch.autograd.grad(ref, (x, conv.weight), g)
    gx, gw = torch.autograd.grad(upsample_conv(x, conv), (x, conv.weight), g)
    assert (gx - gx_ref).abs().max() < 1e-10 and (gw - gw_ref).abs().max() < 1e-10


def test_decoder_fast_path_matches_published_order():
    torch.manual_seed(0)
    m = build_cvae("smoke", 3, kernel_size=5).eval()
    z, y = torch.randn(4, 8), _onehot([0, 1, 2, 0], 3)
    with torch.no_grad():
        fast = m.decode(z, y)
        m.decoder.phase_conv = False
        slow = m.decode(z, y)
    assert (fast - slow).abs().max() < 1e-5


def test_logvar_is_clamped_so_exp_cannot_overflow():
    from cvampose.models.cvae import LOGVAR_MAX, LOGVAR_MIN, build_cvae

    m = build_cvae("smoke", 2).eval()
    x, y = torch.rand(2, 3, m.config.input_size, m.config.input_size), torch.eye(2)
    with torch.no_grad():
        m.encoder.fc_logvar.bias.fill_(1e4)
        assert m.encode(x, y)[1].max().item() == LOGVAR_MAX
        m.encoder.fc_logvar.bias.fill_(-1e4)
        assert m.encode(x, y)[1].min().item() == LOGVAR_MIN
