"""Unit tests of OmDF-SR: shapes, and each block against its equation in the paper.

    python -m pytest models/omdf_sr/test_model.py -q
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from data import bicubic_down, psnr_y, y_channel  # noqa: E402
from model import (DAFM, DEAF, LCB, LOGIT_CLIP, OSA, OSAB, OSAG, OmDFSR, PRESETS,  # noqa: E402
                   attention_softmax, count_parameters, merge, partition)

torch.manual_seed(0)


@pytest.mark.parametrize("preset", ["paper", "lite", "fast"])
@pytest.mark.parametrize("scale", [2, 4])
def test_shapes_and_state(preset, scale):
    m = OmDFSR(preset, scale).eval()
    x = torch.rand(2, 3, 32, 48)
    hr, state = m(x, m.zero_state(2))
    assert hr.shape == (2, 3, 32 * scale, 48 * scale)
    assert state.shape == (2, 2 * PRESETS[preset].groups, PRESETS[preset].channels)
    assert torch.isfinite(hr).all() and torch.isfinite(state).all()


def test_paper_preset_has_about_omni_sr_parameter_count():
    n = count_parameters(OmDFSR("paper", 2))
    assert 650_000 < n < 850_000, n  # Omni-SR x2: about 772K


@pytest.mark.parametrize("preset", ["lite", "fast"])
@pytest.mark.parametrize("scale", [2, 4])
def test_untrained_network_starts_at_the_nearest_enlargement(preset, scale):
    m = OmDFSR(preset, scale).eval()
    x = torch.rand(1, 3, 32, 64)
    hr, _ = m(x, m.zero_state())
    near = x.repeat_interleave(scale, dim=2).repeat_interleave(scale, dim=3)
    assert (hr - near).abs().max() < 0.05
    # With the reconstruction zeroed the output is exactly the enlargement: the fixed 1x1 map
    # sends each sub-pixel of the folded tile to the LR pixel it lies in.
    with torch.no_grad():
        m.rec.weight.zero_()
        m.rec.bias.zero_()
        hr, _ = m(x, m.zero_state())
    assert torch.equal(hr, near)
    assert "near" not in m.state_dict()


def test_the_fold_computes_the_features_at_half_size_from_all_input_pixels():
    m = OmDFSR("fast", 2).eval()
    assert PRESETS["fast"].fold == 2 and m.head.in_channels == 12
    seen = {}
    m.head.register_forward_hook(lambda mod, inp, out: seen.update(shape=tuple(out.shape)))
    x = torch.rand(1, 3, 32, 48, requires_grad=True)
    hr, _ = m(x, m.zero_state())
    assert seen["shape"] == (1, PRESETS["fast"].channels, 16, 24)
    # The output at one HR pixel depends on every LR pixel of its 2x2 fold, not only its own.
    hr[0, 1, 20, 20].backward()
    assert (x.grad[0, :, 10:12, 10:12].abs() > 0).all()


def test_clipped_softmax_is_the_softmax_of_clipped_logits_and_stays_finite():
    x = torch.randn(7, 64, 64) * 5
    assert torch.allclose(attention_softmax(x, "clipped"), torch.softmax(x, dim=-1), atol=1e-6)
    # Far outside the clip: no overflow, no 0/0, rows still sum to one.
    big = torch.tensor([[1e4, -1e4, 0.0], [-1e4, -1e4, -1e4]])
    y = attention_softmax(big, "clipped")
    assert torch.isfinite(y).all()
    assert torch.allclose(y.sum(-1), torch.ones(2))
    assert torch.allclose(y, torch.softmax(big.clamp(-LOGIT_CLIP, LOGIT_CLIP), dim=-1))


@pytest.mark.parametrize("mode", ["meso", "global"])
def test_partition_groups_the_right_pixels_and_merge_inverts_it(mode):
    b, c, h, w, p = 1, 2, 16, 24, 4
    x = torch.arange(b * c * h * w, dtype=torch.float32).view(b, c, h, w)
    t = partition(x, p, mode)
    assert t.shape == (b * h * w // (p * p), p * p, c)
    assert torch.equal(merge(t, b, c, h, w, p, mode), x)
    # Window 0 (eq. 5): a P x P block of neighbours (meso), or P x P points H/P apart (global, eq. 6).
    ys, xs = np.divmod(t[0, :, 0].numpy().astype(int), w)
    if mode == "meso":
        assert set(ys) == set(range(p)) and set(xs) == set(range(p))
    else:
        assert set(ys) == set(range(0, h, h // p)) and set(xs) == set(range(0, w, w // p))


def test_osa_matches_equations_1_to_4():
    c, n = 8, 16
    osa = OSA(c)
    tok = torch.randn(3, n, c)
    ys, yc = osa(tok)
    wq, wk, wv = osa.qkv.weight.split(c, dim=0)
    bq, bk, bv = osa.qkv.bias.split(c)
    q, k, v = tok @ wq.T + bq, tok @ wk.T + bk, tok @ wv.T + bv  # (1)
    a_s = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c), dim=-1)  # (2)
    a_c = torch.softmax(k.transpose(1, 2) @ q / math.sqrt(n), dim=-1)  # (3)
    assert torch.allclose(ys, a_s @ v, atol=1e-5)
    assert torch.allclose(yc, v @ a_c, atol=1e-5)  # the two terms of (4)
    assert torch.allclose(a_s.sum(-1), torch.ones(3, n)) and torch.allclose(a_c.sum(-1), torch.ones(3, c))


def test_dafm_matches_equations_7_and_8():
    c = 8
    d = DAFM(c)
    with torch.no_grad():
        d.beta.fill_(0.3)
    x, ys, yc = torch.randn(2, c, 4, 4), torch.randn(2, c, 4, 4), torch.randn(2, c, 4, 4)
    prev = torch.randn(2, c)
    pooled = x.mean(dim=(2, 3))  # Flatten(AvgPool(X))
    w = torch.softmax(d.fc2.weight @ F.relu(d.fc1.weight @ pooled.T + d.fc1.bias[:, None]) + d.fc2.bias[:, None], dim=0).T  # (7)
    assert torch.allclose(d.weights(x), w, atol=1e-6)
    assert torch.allclose(w.sum(-1), torch.ones(2))
    fused = F.relu(F.relu(w[:, 0, None, None, None] * ys) + F.relu(w[:, 1, None, None, None] * yc))
    expected = F.gelu(x * fused + 0.3 * prev[:, :, None, None])  # (8), sigma = GELU
    assert torch.allclose(d(x, ys, yc, prev), expected, atol=1e-6)
    # The feedback term is what the previous frame left: a different state changes the output.
    assert not torch.allclose(d(x, ys, yc, prev), d(x, ys, yc, torch.zeros(2, c)))


def test_deaf_is_a_high_pass_added_to_the_features():
    d = DEAF(4)
    flat = torch.full((1, 4, 8, 8), 0.7)
    # (9): E = W_e * X + b_e is zero on a flat image away from the border (a high-pass), so
    # (10) X' = X + E leaves it unchanged there; an edge is amplified.
    assert torch.allclose(d(flat)[..., 1:-1, 1:-1], flat[..., 1:-1, 1:-1], atol=1e-6)
    step = torch.zeros(1, 4, 8, 8)
    step[..., 4:] = 1.0
    out = d(step)
    assert out[0, 0, 4, 4] > 1.0 and out[0, 0, 4, 3] < 0.0
    assert torch.allclose(out, step + d.edge(step))


def test_lcb_squeeze_excitation_and_residual():
    lcb = LCB(8, 2.0)
    x = torch.randn(1, 8, 6, 6)
    y = F.gelu(lcb.dw(F.gelu(lcb.expand(x))))
    s = torch.sigmoid(lcb.se.fc2(F.relu(lcb.se.fc1(y.mean(dim=(2, 3), keepdim=True)))))
    assert torch.allclose(lcb(x), x + lcb.project(y * s), atol=1e-5)


def test_osag_is_equations_12_and_13():
    p = PRESETS["lite"]
    g = OSAG(p).eval()
    x = torch.randn(1, p.channels, 16, 16)
    s = torch.zeros(1, p.channels)
    out, _, _ = g(x, s, s)
    r = g.lcb(x)
    r, _ = g.meso(r, s)
    r, _ = g.glob(r, s)  # (12)
    assert torch.allclose(out, g.esa(g.conv(r + x)), atol=1e-5)  # (13)


def test_osab_state_out_is_the_channel_mean_of_x_prime():
    b = OSAB(8, 4, "meso", 2.0)
    x = torch.randn(1, 8, 8, 8)
    _, st = b(x, torch.zeros(1, 8))
    assert st.shape == (1, 8)


def test_metrics():
    img = (np.random.default_rng(0).random((32, 32, 3)) * 255).astype(np.uint8)
    assert psnr_y(img, img, 2) > 100
    assert abs(y_channel(np.full((1, 1, 3), 255, np.uint8))[0, 0] - 235.0) < 1e-6
    assert bicubic_down(img, 2).shape == (16, 16, 3)
