"""MAFNet network: shapes, gradients, parameter counts (Table I), AFFA, AAHF, cost volume."""
import math
from unittest import mock

import pytest
import torch
import torch.nn.functional as F

from mafnet_ros.model import VARIANTS, MAFNet, MAFNetConfig, loss_pixel_counts, mafnet_loss
from mafnet_ros.model.aahf import AAHF, adaptive_pool_matrix
from mafnet_ros.model.affa import AFFA, dft_band_filter, normalized_radius
from mafnet_ros.model.cost_volume import groupwise_correlation_volume
from mafnet_ros.model.loss import two_hot_cross_entropy
from mafnet_ros.model.upsample import regression_confidence

TABLE_I_PARAMS_M = {"baseline": 3.69, "affa": 3.81, "mafnet": 3.82}


def count(model):
    return sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("variant", VARIANTS)
def test_parameter_count_matches_table_1(variant):
    n = count(MAFNet(MAFNetConfig(variant=variant))) / 1e6
    assert abs(n - TABLE_I_PARAMS_M[variant]) / TABLE_I_PARAMS_M[variant] < 0.03, n


def test_module_deltas_match_table_1():
    """AFFA adds ~0.12 M and AAHF ~0.01 M: the frequency volumes share one aggregation."""
    n = {v: count(MAFNet(MAFNetConfig(variant=v))) for v in VARIANTS}
    assert 0.09e6 < n["affa"] - n["baseline"] < 0.15e6
    assert 0.0e6 < n["mafnet"] - n["affa"] < 0.02e6


@pytest.mark.parametrize("variant", VARIANTS)
def test_forward_backward_every_parameter_gets_gradient(variant):
    torch.manual_seed(0)
    model = MAFNet(MAFNetConfig(variant=variant)).train()
    left = torch.rand(2, 3, 64, 128) * 255
    right = torch.roll(left, -3, 3)
    out = model(left, right)
    assert out["d0"].shape == (2, 1, 16, 32) and out["d1"].shape == (2, 1, 64, 128)
    gt = torch.full((2, 1, 64, 128), 3.0)
    loss, _ = mafnet_loss(out, gt, torch.ones_like(gt, dtype=torch.bool), 192)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero, zero


def test_eval_outputs_and_aux():
    model = MAFNet(MAFNetConfig()).eval()
    x = torch.rand(1, 3, 64, 96) * 255
    with torch.no_grad():
        d1 = model(x, x)
        aux = model(x, x, aux=True)
    assert d1.shape == (1, 1, 64, 96)
    assert torch.equal(d1, aux["d1"])
    assert aux["d0"].shape == (1, 1, 16, 24) and aux["a_high"].shape == (1, 1, 16, 24)
    c = aux["confidence"]
    assert c.shape == (1, 1, 64, 96) and c.min() >= 0 and c.max() <= 1 + 1e-6
    # D1 lies in the regression range [0, D - 4].
    assert d1.min() >= 0 and d1.max() <= 188 + 1e-3


def test_regression_confidence_is_the_reciprocal_perplexity():
    """exp(-H(P)) per pixel: 1 one-hot, 1/2 for two equal candidates however far apart (the bimodal
    code that Eq. (3)'s mean-only loss allows), 1/n for n equal ones, 1/48 uniform; zeros are fine."""
    prob = torch.zeros(1, 48, 1, 5)
    prob[0, 7, 0, 0] = 1
    prob[0, [4, 7], 0, 1] = 0.5
    prob[0, [4, 5], 0, 2] = 0.5
    prob[0, :4, 0, 3] = 0.25
    prob[0, :, 0, 4] = 1 / 48
    c = regression_confidence(prob)
    assert c.shape == (1, 1, 1, 5)
    torch.testing.assert_close(c.flatten(), torch.tensor([1, 0.5, 0.5, 0.25, 1 / 48]), rtol=1e-5, atol=1e-6)
    # sharper beats flatter at the same mean
    sharp, flat = torch.zeros(1, 48, 1, 1), torch.zeros(1, 48, 1, 1)
    sharp[0, [9, 10, 11], 0, 0] = torch.tensor([0.1, 0.8, 0.1])
    flat[0, 6:15, 0, 0] = 1 / 9
    assert regression_confidence(sharp) > regression_confidence(flat)


def test_size_not_multiple_of_32_is_a_clear_error():
    model = MAFNet(MAFNetConfig()).eval()
    x = torch.rand(1, 3, 60, 96)
    with pytest.raises(ValueError, match="multiples of 32"):
        model(x, x)
    with pytest.raises(ValueError, match="differ"):
        model(torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 128))


@pytest.mark.parametrize("width,candidates", [(10, 4), (8, 4), (3, 4), (37, 5), (16, 16)])
def test_groupwise_correlation_matches_equation_1(width, candidates):
    """Every (group, candidate) against Eq. (1) computed by hand, at widths that are and are not
    multiples of the banded implementation's block, and narrower than the disparity range."""
    torch.manual_seed(0)
    fl, fr = torch.randn(2, 8, 3, width), torch.randn(2, 8, 3, width)
    vol = groupwise_correlation_volume(fl, fr, num_groups=2, num_candidates=candidates)
    assert vol.shape == (2, 2 * candidates, 3, width)
    vol = vol.reshape(2, 2, candidates, 3, width)
    for g in range(2):
        for d in range(candidates):
            ref = torch.zeros(2, 3, width)
            a, b = fl[:, 4 * g:4 * g + 4], fr[:, 4 * g:4 * g + 4]
            if d < width:
                ref[..., d:] = (a[..., d:] * b[..., : width - d]).mean(1)
            torch.testing.assert_close(vol[:, g, d], ref)


def test_affa_masks_at_dc_and_highest_frequency_and_gradients():
    affa = AFFA((48, 64, 192), 16, tau_low=0.25, tau_high=0.25, gamma=0.05)
    r = normalized_radius(16, 32, torch.zeros(1))
    assert r[0, 0] == 0 and abs(float(r.max()) - 1.0) < 1e-6
    ref = torch.sqrt(torch.fft.fftfreq(16)[:, None] ** 2 + torch.fft.rfftfreq(32)[None] ** 2) / math.sqrt(0.5)
    torch.testing.assert_close(r, ref)
    m_low, m_high = affa.masks(r)
    assert m_low[0, 0] > 0.99 and m_high[0, 0] < 0.01
    corner = r.argmax()
    assert m_high.flatten()[corner] > 0.99 and m_low.flatten()[corner] < 0.01
    (m_low.sum() + m_high.sum()).backward()
    for p in (affa.tau_low, affa.tau_high, affa.gamma_raw):
        assert p.grad is not None and p.grad.abs() > 0
    assert affa.gamma > 0


def test_affa_masks_are_float32_under_bf16_autocast():
    """Training's bf16 autocast (CPU) gets the masks inference gets: a radius in bf16 quantised
    them by ~0.02 and trained a filter that fp32 inference does not run."""
    torch.manual_seed(0)
    affa = AFFA((48, 64, 192), 16, tau_low=0.3, tau_high=0.2, gamma=0.05)
    x = torch.randn(1, 16, 24, 40)
    ref_low, ref_high = affa.masks(normalized_radius(24, 40, x))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        xb = affa.fuse(torch.randn(1, 304, 24, 40))
        assert xb.dtype == torch.bfloat16
        m_low, m_high = affa.masks(normalized_radius(24, 40, xb))
    assert m_low.dtype == m_high.dtype == torch.float32
    torch.testing.assert_close(m_low, ref_low, rtol=0, atol=1e-6)
    torch.testing.assert_close(m_high, ref_high, rtol=0, atol=1e-6)


@pytest.mark.parametrize("size", [(16, 32), (15, 22), (8, 9)])
def test_dft_band_filter_equals_torch_fft(size):
    torch.manual_seed(0)
    h, w = size
    x = torch.randn(2, 3, h, w)
    r = normalized_radius(h, w, x)
    masks = [torch.sigmoid((0.3 - r) / 0.05), torch.sigmoid((r - 0.2) / 0.1)]
    got = dft_band_filter(x, masks)
    for g, m in zip(got, masks):
        ref = torch.fft.irfft2(torch.fft.rfft2(x) * m, s=(h, w))
        assert (g - ref).abs().max() < 1e-4


def test_affa_exportable_path_matches_fft_path():
    torch.manual_seed(0)
    affa = AFFA((48, 64, 192), 16, 0.25, 0.25, 0.05).eval()
    feats = [torch.randn(1, 48, 16, 24), torch.randn(1, 64, 8, 12), torch.randn(1, 192, 4, 6)]
    with torch.no_grad():
        a = affa(feats)
        affa.exportable = True
        b = affa(feats)
    assert (a - b).abs().max() < 1e-4


def test_adaptive_pool_matrix_equals_adaptive_avg_pool():
    x = torch.randn(2, 5, 13, 37)
    ph, pw = adaptive_pool_matrix(13, 8, x), adaptive_pool_matrix(37, 16, x)
    torch.testing.assert_close(ph @ x @ pw.t(), F.adaptive_avg_pool2d(x, (8, 16)))
    small = adaptive_pool_matrix(4, 8, x)  # fewer rows than tokens: every bin still non-empty
    assert torch.allclose(small.sum(1), torch.ones(8))


def allocated_bytes(fn) -> int:
    """Total bytes allocated by the CPU ops of fn(), measured with the torch profiler."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    return sum(max(e.cpu_memory_usage, 0) for e in prof.key_averages())


def test_aahf_memory_grows_linearly_in_tokens():
    """Allocations at 4x the tokens are ~4x (linear), while full self-attention's are ~16x."""
    torch.manual_seed(0)
    aahf = AAHF(96, 48, 16, (8, 16)).eval()

    def run(h, w):
        a, b = torch.randn(1, 48, h, w), torch.randn(1, 48, h, w)
        with torch.no_grad():
            aahf(a, b)

    def full_attention(h, w):
        x = torch.randn(1, h * w, 16)
        with torch.no_grad():
            torch.softmax(x @ x.transpose(1, 2), -1) @ x

    small, large = allocated_bytes(lambda: run(32, 64)), allocated_bytes(lambda: run(64, 128))
    ratio = large / small
    full_ratio = allocated_bytes(lambda: full_attention(64, 128)) / allocated_bytes(lambda: full_attention(32, 64))
    assert 3.0 < ratio < 5.0, ratio
    assert full_ratio > 10, full_ratio


def test_loss_uses_equation_3_and_valid_pixels():
    d1 = torch.zeros(1, 1, 8, 8)
    d0 = torch.zeros(1, 1, 2, 2)
    gt = torch.full((1, 1, 8, 8), 4.0)
    valid = torch.ones_like(gt, dtype=torch.bool)
    loss, terms = mafnet_loss({"d0": d0, "d1": d1}, gt, valid, 192)
    # D1 error 4 px -> smooth L1 3.5; D0 error 1 (1/4 units) -> 0.5.
    assert abs(float(terms["loss_d1"]) - 3.5) < 1e-6 and abs(float(terms["loss_d0"]) - 0.5) < 1e-6
    assert abs(float(loss) - (0.3 * 0.5 + 3.5)) < 1e-6
    gt_out = gt.clone()
    gt_out[..., :4, :] = 500.0  # beyond max disparity: ignored
    _, t2 = mafnet_loss({"d0": d0, "d1": d1}, gt_out, valid, 192)
    assert abs(float(t2["loss_d1"]) - 3.5) < 1e-6


def test_two_hot_cross_entropy_by_hand():
    """-(1 - f) log P(floor g) - f log P(floor g + 1) at D_gt^{1/4} = g; the top candidate takes all past it;
    only mask4's pixels count; a uniform P costs log(D/4) whatever the target."""
    p = torch.full((1, 48, 1, 3), 1e-3)
    p[0, 3, 0, :], p[0, 4, 0, :], p[0, 47, 0, :] = 0.5, 0.25, 0.2
    p = p / p.sum(1, keepdim=True)
    cost = torch.log(p) + 7.0  # logits: any constant shift
    gt4 = torch.tensor([3.25, 47.6, 10.0]).view(1, 1, 1, 3)
    mask4 = torch.tensor([True, True, False]).view(1, 1, 1, 3)
    want = [-(0.75 * math.log(p[0, 3, 0, 0]) + 0.25 * math.log(p[0, 4, 0, 0])), -math.log(p[0, 47, 0, 1])]
    assert abs(float(two_hot_cross_entropy(cost, gt4, mask4).mean()) - sum(want) / 2) < 1e-5
    assert abs(float(two_hot_cross_entropy(cost, gt4, mask4).sum()) - sum(want)) < 1e-5
    uniform = torch.zeros(1, 48, 1, 3)
    assert abs(float(two_hot_cross_entropy(uniform, gt4, mask4).mean()) - math.log(48)) < 1e-5


def test_unimodal_weight_adds_the_two_hot_term_only_when_set():
    g = torch.Generator().manual_seed(1)
    out = {"d0": torch.rand(2, 1, 4, 4, generator=g) * 10, "d1": torch.rand(2, 1, 16, 16, generator=g) * 40,
           "cost": torch.randn(2, 48, 4, 4, generator=g)}
    gt = torch.rand(2, 1, 16, 16, generator=g) * 40
    valid = torch.rand(2, 1, 16, 16, generator=g) < 0.6
    plain, t0 = mafnet_loss(out, gt, valid, 192)
    assert "loss_unimodal" not in t0
    both, t1 = mafnet_loss(out, gt, valid, 192, unimodal_weight=0.2)
    gt4, mask4 = gt[..., ::4, ::4] / 4, (valid & (gt > 0) & (gt < 192))[..., ::4, ::4]
    lu = two_hot_cross_entropy(out["cost"], gt4, mask4).mean()
    assert abs(float(t1["loss_unimodal"]) - float(lu)) < 1e-6
    assert abs(float(both) - float(plain) - 0.2 * float(lu)) < 1e-5
    # DDP's rule holds for the term too: two halves over half the global counts average to the whole
    counts = loss_pixel_counts(gt, valid, 192)
    halves = [mafnet_loss({k: v[i:i + 1] for k, v in out.items()}, gt[i:i + 1], valid[i:i + 1], 192,
                          pixel_counts=counts / 2, unimodal_weight=0.2)[0] for i in range(2)]
    assert abs(float(sum(halves) / 2) - float(both)) < 1e-5


def test_loss_with_global_pixel_counts_is_the_pooled_mean():
    """DDP's rule: two ranks, each dividing by half the global counts, average to the loss of the
    whole batch pooled in one process, however unequal their valid pixels (sparse GT)."""
    g = torch.Generator().manual_seed(0)
    out = {"d0": torch.rand(2, 1, 4, 4, generator=g) * 10, "d1": torch.rand(2, 1, 16, 16, generator=g) * 40}
    gt = torch.rand(2, 1, 16, 16, generator=g) * 40
    valid = torch.ones_like(gt, dtype=torch.bool)
    valid[0] = torch.rand(1, 16, 16, generator=g) < 0.9
    valid[1] = torch.rand(1, 16, 16, generator=g) < 0.2
    whole, _ = mafnet_loss(out, gt, valid, 192)
    counts = loss_pixel_counts(gt, valid, 192)
    halves = [mafnet_loss({k: v[i:i + 1] for k, v in out.items()}, gt[i:i + 1], valid[i:i + 1], 192,
                          pixel_counts=counts / 2)[0] for i in range(2)]
    assert abs(float(sum(halves) / 2) - float(whole)) < 1e-5
    own = [mafnet_loss({k: v[i:i + 1] for k, v in out.items()}, gt[i:i + 1], valid[i:i + 1], 192)[0]
           for i in range(2)]
    assert abs(float(sum(own) / 2) - float(whole)) > 1e-3  # each rank's own mean: another loss
    mine, _ = mafnet_loss(out, gt, valid, 192, pixel_counts=counts)
    assert abs(float(mine) - float(whole)) < 1e-5


def test_config_round_trip():
    cfg = MAFNetConfig(variant="affa", max_disparity=128)
    assert MAFNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="variant"):
        MAFNetConfig(variant="nope")


def test_regression_and_upsampling_stay_float32_under_autocast():
    """Under bf16 autocast (CPU training with --cpu-bf16, precision bf16) D0 and D1 are float32:
    in bf16 a disparity between 128 and 256 px could only be a whole number of pixels."""
    torch.manual_seed(0)
    model = MAFNet(MAFNetConfig(variant="mafnet")).train()
    left = torch.rand(1, 3, 64, 128) * 255
    right = torch.roll(left, -6, dims=3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(left, right)
    assert out["d0"].dtype == out["d1"].dtype == torch.float32
    assert torch.unique(out["d1"]).numel() > 0.9 * out["d1"].numel()
    model.eval()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        aux = model(left, right, aux=True)
    assert aux["d1"].dtype == aux["confidence"].dtype == torch.float32


def test_strided_depthwise_conv_trains_in_fp32_under_cpu_autocast():
    """The strided depthwise layers run in fp32 when training under CPU bf16 autocast (oneDNN's
    bf16 backward of them is ~5x slower), bf16 otherwise; same weights and state-dict names."""
    from torch import nn

    from mafnet_ros.model.layers import ConvBNAct, InvertedResidual, StridedDepthwiseConv2d

    torch.manual_seed(0)
    conv = StridedDepthwiseConv2d(8, 8, 3, 2, 1, groups=8, bias=False)
    x = torch.randn(2, 8, 16, 16, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = conv(x.bfloat16())
    assert y.dtype == torch.bfloat16
    exact = F.conv2d(x.bfloat16().float(), conv.weight, None, 2, 1, 1, 8).bfloat16()  # fp32 arithmetic
    assert torch.equal(y, exact)
    y.float().sum().backward()
    assert conv.weight.grad is not None and conv.weight.grad.dtype == torch.float32 and x.grad is not None
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):  # inference: autocast's bf16 conv
        plain = F.conv2d(x.bfloat16(), conv.weight.bfloat16(), None, 2, 1, 1, 8)
        assert torch.equal(conv(x.bfloat16()), plain)
    assert torch.equal(conv(x), F.conv2d(x, conv.weight, None, 2, 1, 1, 8))  # no autocast: as nn.Conv2d
    # chosen only for strided depthwise layers; a plain Conv2d's state dict
    block = InvertedResidual(8, 16, 2)
    kinds = [type(m) for m in block.modules() if isinstance(m, nn.Conv2d)]
    assert kinds == [nn.Conv2d, StridedDepthwiseConv2d, nn.Conv2d]
    assert type(InvertedResidual(8, 8, 1).block[1][0]) is nn.Conv2d and type(ConvBNAct(3, 8, 3, 2)[0]) is nn.Conv2d
    assert list(ConvBNAct(8, 8, 3, 2, groups=8).state_dict()) == list(ConvBNAct(8, 8, 3, 1, groups=8).state_dict())


def test_relu6_is_in_place_only_in_inference_not_training_or_export():
    from mafnet_ros.model.layers import ReLU6

    x = torch.linspace(-3, 9, 50)
    want = x.clamp(0, 6)
    with torch.no_grad():
        y = x.clone()
        assert ReLU6()(y).data_ptr() == y.data_ptr() and torch.equal(y, want)  # inference: in place
    z = x.clone().requires_grad_(True)
    t = z * 1
    out = ReLU6()(t)
    assert torch.equal(out, want) and out.data_ptr() != t.data_ptr() and torch.equal(t, x)  # training: a new tensor
    out.sum().backward()
    assert torch.equal(z.grad, ((x > 0) & (x < 6)).float())
    with torch.no_grad(), mock.patch("torch.compiler.is_exporting", return_value=True):
        y = x.clone()
        out = ReLU6()(y)
        assert torch.equal(out, want) and out.data_ptr() != y.data_ptr() and torch.equal(y, x)  # exporting: a new tensor
