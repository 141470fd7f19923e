"""The detector's shared network parts: config, network, polar layer, anchors, loss, decoding."""
import json
import math

import cv2
import numpy as np
import pytest
import torch

from detector.anchors import (
    AnchorSet,
    anchor_grid,
    assign,
    build_targets,
    compute_anchors,
    decode,
    default_anchors,
    encode,
    periodic_kmeans,
)
from detector.config import PRESETS, DetectorConfig, paper_angle_to_yaw, preset
from detector.decode import decode_outputs
from detector.loss import detection_loss, focal_loss
from detector.net import HeadOutput, build_network
from detector.polar_layer import PolarToBEV
from detector.uncertainty import (
    GAUSSIAN_2D_SHARE,
    box_uncertainty,
    implied_position_share,
    implied_share_1d,
    implied_variance,
    mahalanobis2,
)
from geometry.angles import wrap_half_pi
from geometry.boxes import normalize_boxes, rotated_iou
from radar.grid import BEVGrid, PolarGrid, polar_lookup

torch.set_num_threads(1)


def tiny(cfg: DetectorConfig) -> DetectorConfig:
    return cfg.replace(base_channels=4, bottleneck_expansion=2, neck_channels=4)


# ----------------------------------------------------------------------------- config

def test_config_round_trip_and_validation():
    for cfg in PRESETS.values():
        d = json.loads(json.dumps(cfg.to_dict()))
        assert DetectorConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown detector config keys: bogus"):
        DetectorConfig.from_dict({**PRESETS["paper"].to_dict(), "bogus": 1})
    with pytest.raises(ValueError, match="unknown data format"):
        preset("cpu-small", data_format="img-doppler")
    with pytest.raises(ValueError, match="unknown detector config"):
        preset("huge")
    p = preset("paper")
    assert (p.bev_resolution, p.iterations, p.cosine_period, p.batch_size, p.lr) == (0.125, 500_000, 100_000, 4, 5e-4)
    assert (p.w0, p.focal_alpha, p.focal_gamma, p.score_threshold, p.nms_iou) == (100.0, 0.25, 2.0, 0.5, 1e-4)
    assert preset("cpu-small").bev_grid().shape == (160, 320)


# ----------------------------------------------------------------------------- network

@pytest.mark.parametrize("name,fmt,head", [("cpu-small", "img-music", (40, 80)), ("cpu-small", "data-fft", (40, 80)),
                                           ("paper", "img-fft", (80, 160)), ("paper", "data-music", (80, 160))])
def test_output_shapes_for_both_presets(name, fmt, head):
    cfg = tiny(preset(name, data_format=fmt))
    net = build_network(cfg).eval()
    assert cfg.head_grid().shape == head
    x = torch.randn(2, *cfg.input_shape)
    if cfg.is_polar:
        assert cfg.input_shape[1:] == PolarGrid.covering(cfg.bev_grid()).shape
    with torch.no_grad():
        out = net(x)
    assert out.obj.shape == (2, 3, *head)
    assert out.reg.shape == out.log_sigma.shape == (2, 3, 6, *head)
    assert (out.log_sigma > cfg.log_sigma_min).all() and (out.log_sigma < cfg.log_sigma_max).all()
    with pytest.raises(ValueError, match="input must be"):
        net(torch.randn(1, 1, 64, 64))


def test_lidar_three_channel_and_stride_two():
    cfg = tiny(preset("cpu-small", data_format="lidar-bev", in_channels=3, output_stride=2))
    with torch.no_grad():
        out = build_network(cfg).eval()(torch.randn(1, 3, 160, 320))
    assert out.obj.shape == (1, 3, 80, 160)


# ----------------------------------------------------------------------------- polar layer

def _smooth_polar_image(polar: PolarGrid, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r, c = np.meshgrid(np.arange(polar.n_range), np.arange(polar.n_azimuth), indexing="ij")
    img = np.zeros(polar.shape)
    for _ in range(6):
        fr, fc, ph = rng.uniform(0.005, 0.05), rng.uniform(0.005, 0.05), rng.uniform(0, 2 * np.pi)
        img += rng.uniform(0.2, 1.0) * np.sin(fr * r + fc * c + ph)
    return img.astype(np.float32)


def test_polar_layer_matches_cv2_remap():
    bev = BEVGrid()
    polar = PolarGrid.covering(bev)
    img = _smooth_polar_image(polar)
    row, col = polar_lookup(bev, polar)
    ref = cv2.remap(img, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    layer = PolarToBEV(polar, bev, stride=1)
    out = layer(torch.from_numpy(img)[None, None])[0, 0].numpy()
    assert out.shape == bev.shape
    # cv2 quantises bilinear weights to 1/32 px; the image's gradient is below 0.2 per pixel.
    err = np.abs(out - ref)
    assert err.max() < 0.2 / 32 and err.mean() < 1e-3
    # and it is really a resampling: an unrelated image does not match
    other = cv2.remap(_smooth_polar_image(polar, 1), col, row, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    assert np.abs(out - other).mean() > 0.1


def test_strided_polar_layer_convention():
    """Feature i of a stride-4 map sits on polar pixel 4i (our stem's alignment)."""
    bev, head = BEVGrid(), BEVGrid(1.0)
    polar = PolarGrid.covering(bev)
    img = _smooth_polar_image(polar, 2)
    row, col = polar_lookup(head, polar)
    ref = cv2.remap(img, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    feats = torch.from_numpy(np.ascontiguousarray(img[::4, ::4]))[None, None]
    good = np.abs(PolarToBEV(polar, head, stride=4)(feats)[0, 0].numpy() - ref).mean()
    wrong = np.abs(PolarToBEV(polar, head, stride=4, offset=1.5)(feats)[0, 0].numpy() - ref).mean()
    assert good < 0.5 * wrong
    with pytest.raises(ValueError, match="polar features must be 95 x 128"):
        PolarToBEV(polar, head, stride=4)(torch.zeros(1, 1, 96, 128))


def test_gradient_flows_through_polar_layer():
    polar = PolarGrid(n_range=14, n_azimuth=16)
    bev = BEVGrid(0.25, x_max=1.5, y_half=1.0)
    layer = PolarToBEV(polar, bev).double()
    x = torch.randn(1, 2, *polar.shape, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(layer, (x,), eps=1e-6, atol=1e-6)
    # end to end: a data-fft network passes gradient back to its polar input
    cfg = tiny(preset("cpu-small", data_format="data-fft"))
    net = build_network(cfg)
    xin = torch.randn(1, *cfg.input_shape, requires_grad=True)
    out = net(xin)
    (out.obj.sum() + out.reg.sum()).backward()
    assert torch.isfinite(xin.grad).all() and xin.grad.abs().sum() > 0
    assert net.encoder.stem[0][0].weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- anchors

def test_default_anchors_map_paper_angles():
    a = default_anchors()
    assert (a.length, a.width) == (4.6, 1.9)
    np.testing.assert_allclose(np.degrees(a.yaws), [-60.0, 25.0, 46.0], atol=1e-9)
    assert paper_angle_to_yaw(90.0) == 0.0  # along boresight
    assert paper_angle_to_yaw(0.0) == -math.pi / 2  # 180 deg and 0 deg are the same front-less box
    assert AnchorSet.from_dict(json.loads(json.dumps(a.to_dict()))) == a
    assert AnchorSet.from_config(preset("cpu-small")) == a


def test_periodic_kmeans_clusters_across_the_wrap():
    rng = np.random.default_rng(3)
    wrap = rng.normal(0.0, 0.04, 200) + math.pi / 2  # straddles +-pi/2
    yaws = wrap_half_pi(np.concatenate([wrap, rng.normal(0.2, 0.04, 150), rng.normal(-0.7, 0.04, 120)]))
    assert (yaws[:200] < 0).sum() > 50 and (yaws[:200] > 0).sum() > 50  # really split across the boundary
    c = periodic_kmeans(yaws, 3)
    assert np.all((c >= -math.pi / 2) & (c < math.pi / 2))
    for want in (-math.pi / 2, 0.2, -0.7):
        assert np.min(np.abs(wrap_half_pi(c - want))) < 0.02
    labels = np.abs(wrap_half_pi(yaws[:, None] - c[None])).argmin(1)
    assert len(set(labels[:200])) == 1  # the wrap cluster is one cluster
    # fewer distinct yaws than k still yields k distinct centres
    assert len(set(np.round(periodic_kmeans(np.zeros(10), 3), 6))) == 3


def test_compute_anchors_mean_size_from_normalised_boxes():
    boxes = np.array([[10, 0, 4.0, 2.0, 0.1], [12, 3, 2.0, 5.0, 0.1], [20, 0, 4.5, 1.8, 1.5]])
    a = compute_anchors(boxes)
    assert a.length == pytest.approx((4.0 + 5.0 + 4.5) / 3) and a.width == pytest.approx((2.0 + 2.0 + 1.8) / 3)
    assert a.num == 3
    with pytest.raises(ValueError, match="no ground-truth boxes"):
        compute_anchors(np.zeros((0, 5)))


def test_encode_decode_round_trip():
    rng = np.random.default_rng(0)
    n = 500
    anchors = np.stack([rng.uniform(0, 40, n), rng.uniform(-40, 40, n), np.full(n, 4.6), np.full(n, 1.9),
                        rng.uniform(-math.pi / 2, math.pi / 2, n)], 1)
    boxes = np.stack([anchors[:, 0] + rng.normal(0, 0.5, n), anchors[:, 1] + rng.normal(0, 0.5, n),
                      rng.uniform(3, 6, n), rng.uniform(1.5, 2.5, n), rng.uniform(-3, 3, n)], 1)
    off = encode(boxes, anchors)
    assert np.all(off[:, 4] >= 0)  # the angle offset is wrapped to [-pi/2, pi/2)
    back = decode(off, anchors)
    np.testing.assert_allclose(back[:, :4], boxes[:, :4], atol=1e-9)
    np.testing.assert_allclose(wrap_half_pi(back[:, 4] - boxes[:, 4]), 0, atol=1e-9)
    # offsets live in the anchor frame, normalised by its size
    o = encode(np.array([[1.0, 1.0, 4.6, 1.9, math.pi / 2]]), np.array([[0.0, 0.0, 4.6, 1.9, math.pi / 2]]))[0]
    np.testing.assert_allclose(o, [1 / 4.6, -1 / 1.9, 0, 0, 1, 0], atol=1e-12)


def test_best_anchor_assignment_and_targets():
    anchors = default_anchors()
    grid = BEVGrid(1.0)
    gt = np.array([[20.3, 5.2, 4.5, 1.8, math.radians(27)],   # best: +25 deg anchor
                   [20.4, 5.3, 4.7, 2.0, math.radians(22)],   # same cell, +25 taken -> next best (+46)
                   [30.5, -10.5, 1.8, 4.4, math.radians(30)],  # width > length: really yaw 120 = -60
                   [45.0, 0.0, 4.6, 1.9, 0.0]])                # outside the grid
    bi, ai, ri, ci = assign(gt, anchors, grid)
    assert list(bi) == [0, 1, 2]
    assert list(ai) == [1, 2, 0]
    r, c = grid.xy_to_rc(gt[:3, 0], gt[:3, 1])
    np.testing.assert_array_equal(ri, np.floor(r + 0.5))
    np.testing.assert_array_equal(ci, np.floor(c + 0.5))
    assert rotated_iou(gt[:1], anchors.boxes_at(20.3, 5.2))[0].argmax() == 1
    t = build_targets([gt, np.zeros((0, 5))], anchors, grid, ignore_list=[None, np.array([[10.2, 0.1, 4, 2, 0]])])
    assert t.cls.shape == t.weight.shape == t.pos.shape == (2, 3, 40, 80) and t.reg.shape == (2, 3, 6, 40, 80)
    assert t.num_pos == 3 and t.pos[0, 1, ri[0], ci[0]]
    ag = anchor_grid(anchors, grid)
    np.testing.assert_allclose(t.reg[0, 1, :, ri[0], ci[0]].numpy(),
                               encode(gt[:1], ag[1, ri[0], ci[0]][None])[0], atol=1e-6)
    rr, cc = grid.xy_to_rc(10.2, 0.1)
    assert (t.weight[1, :, int(np.floor(rr + 0.5)), int(np.floor(cc + 0.5))] == 0).all()
    assert t.weight.sum() == 2 * 3 * 40 * 80 - 3
    # optional ignore threshold: near-duplicate anchors of a box leave the objectness loss
    t2 = build_targets([gt[:1]], anchors, grid, ignore_iou=0.3)
    assert t2.pos.sum() == 1 and t2.weight[t2.pos].all()
    ignored = (t2.weight == 0).nonzero().numpy()
    assert len(ignored) >= 1
    for _, a_i, r_i, c_i in ignored:
        anchor_box = ag[a_i, r_i, c_i][None]
        assert rotated_iou(normalize_boxes(gt[:1]), anchor_box)[0, 0] > 0.3


# ----------------------------------------------------------------------------- loss

def test_focal_loss_hand_computed():
    logits = torch.tensor([2.0, -1.0, 0.5])
    target = torch.tensor([1.0, 0.0, 0.0])
    p = [1 / (1 + math.exp(-v)) for v in (2.0, -1.0, 0.5)]
    want = (0.25 * (1 - p[0]) ** 2 * -math.log(p[0]) + 0.75 * p[1] ** 2 * -math.log(1 - p[1])
            + 0.75 * p[2] ** 2 * -math.log(1 - p[2]))
    assert focal_loss(logits, target).item() == pytest.approx(want, rel=1e-6)
    assert focal_loss(logits, target, weight=torch.tensor([1.0, 1.0, 0.0])).item() == pytest.approx(
        want - 0.75 * p[2] ** 2 * -math.log(1 - p[2]), rel=1e-6)


def _random_outputs(cfg, targets, seed=0):
    g = torch.Generator().manual_seed(seed)
    shp = targets.cls.shape
    return HeadOutput(torch.randn(shp, generator=g), torch.randn(targets.reg.shape, generator=g) * 0.3,
                      torch.randn(targets.reg.shape, generator=g))


def test_variance_loss_and_its_ablation():
    cfg = preset("cpu-small")
    grid = cfg.head_grid()
    gt = [np.array([[10.2, 3.1, 4.4, 1.8, 0.4], [25.0, -12.0, 4.9, 2.0, -1.0]]), np.array([[5.0, 0.5, 4.6, 1.9, 0.8]])]
    t = build_targets(gt, AnchorSet.from_config(cfg), grid)
    out = _random_outputs(cfg, t)
    sel = lambda x: x.permute(0, 1, 3, 4, 2)[t.pos]  # noqa: E731
    sl1 = torch.nn.functional.smooth_l1_loss(sel(out.reg), sel(t.reg), reduction="none", beta=cfg.sl1_beta)
    s = sel(out.log_sigma)
    eq1 = 100 * (sl1 * torch.exp(-s) + s).sum().item() / 3
    plain = detection_loss(out, t, cfg.replace(use_variance=False))
    assert plain["reg"].item() == pytest.approx(100 * sl1.sum().item() / 3, rel=1e-5)
    assert plain["nll"].item() == pytest.approx(plain["reg"].item(), rel=1e-6)
    literal = detection_loss(out, t, cfg.replace(nll_weighting="none"))
    assert literal["reg"].item() == pytest.approx(eq1, rel=1e-5)
    weighted = detection_loss(out, t, cfg)
    assert weighted["nll"].item() == pytest.approx(eq1, rel=1e-5)
    assert weighted["reg"].item() == pytest.approx(
        100 * ((sl1 * torch.exp(-s) + s) * torch.exp(s)).sum().item() / 3, rel=1e-5)
    assert weighted["obj"].item() == pytest.approx(plain["obj"].item())
    # at log sigma = 0 all three coincide; Eq. 1 is minimal in s at sigma = SL1
    zero = HeadOutput(out.obj, out.reg, torch.zeros_like(out.log_sigma))
    assert detection_loss(zero, t, cfg)["reg"].item() == pytest.approx(plain["reg"].item(), rel=1e-5)
    s_opt = torch.log(sl1).detach().requires_grad_(True)
    (sl1 * torch.exp(-s_opt) + s_opt).sum().backward()
    assert s_opt.grad.abs().max() < 1e-5
    # sigma weighting: the prediction's gradient is the plain SL1 gradient, whatever sigma is
    grads = []
    for c in (cfg, cfg.replace(use_variance=False), cfg.replace(nll_weighting="none")):
        reg = out.reg.clone().requires_grad_(True)
        detection_loss(HeadOutput(out.obj, reg, out.log_sigma), t, c)["total"].backward()
        grads.append(reg.grad)
    assert torch.allclose(grads[0], grads[1], atol=1e-6)
    assert not torch.allclose(grads[2], grads[1], atol=1e-3)


# ----------------------------------------------------------------------------- uncertainty

def test_implied_variance_limits_and_quadrature():
    from scipy.integrate import quad
    beta = 1 / 9
    assert implied_variance(100.0, beta) == pytest.approx(2 * 100.0 ** 2, rel=1e-3)   # Laplace
    assert implied_variance(1e-4, beta) == pytest.approx(beta * 1e-4, rel=1e-6)       # Gaussian
    sig = 0.07
    f = lambda e: math.exp(-(0.5 * e * e / beta if abs(e) < beta else abs(e) - 0.5 * beta) / sig)  # noqa: E731
    z = quad(f, 0, beta)[0] + quad(f, beta, np.inf)[0]
    m = quad(lambda e: e * e * f(e), 0, beta)[0] + quad(lambda e: e * e * f(e), beta, np.inf)[0]
    assert implied_variance(sig, beta) == pytest.approx(m / z, rel=1e-8)
    assert implied_share_1d(1e3, beta, 1.0) == pytest.approx(1 - math.exp(-math.sqrt(2)), rel=1e-4)
    assert implied_share_1d(1e-4, beta, 2.0) == pytest.approx(0.9545, abs=1e-4)


def test_position_share_matches_sampling():
    beta = 1 / 9
    assert implied_position_share(1e-5, 1e-5, beta, 1.0)[0] == pytest.approx(GAUSSIAN_2D_SHARE[1], abs=1e-6)
    assert implied_position_share(1e-5, 1e-5, beta, 2.0)[0] == pytest.approx(GAUSSIAN_2D_SHARE[2], abs=1e-6)
    rng = np.random.default_rng(0)
    n = 400_000
    u, v = rng.laplace(0, 50.0, n), rng.laplace(0, 50.0, n)  # sigma >> beta: Laplace of scale sigma
    vx = vy = implied_variance(50.0, beta)
    d2 = mahalanobis2(np.stack([u, v], 1), np.zeros((n, 2)), np.full(n, vx), np.zeros(n), np.full(n, vy))
    for k in (1.0, 2.0):
        assert implied_position_share(50.0, 50.0, beta, k)[0] == pytest.approx((d2 <= k * k).mean(), abs=3e-3)


def test_uncertainty_rotates_with_the_anchor():
    beta = 1 / 9
    sig = np.array([[0.1, 0.1, 0.05, 0.05, 0.02, 0.03]])
    off = np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    u0 = box_uncertainty(off, sig, np.array([[10, 0, 4.6, 1.9, 0.0]]), beta)[0]
    u90 = box_uncertainty(off, sig, np.array([[10, 0, 4.6, 1.9, math.pi / 2]]), beta)[0]
    u45 = box_uncertainty(off, sig, np.array([[10, 0, 4.6, 1.9, math.pi / 4]]), beta)[0]
    v = implied_variance(0.1, beta)
    np.testing.assert_allclose(u0[:3], [4.6 ** 2 * v, 0, 1.9 ** 2 * v], atol=1e-12)   # long axis along x
    np.testing.assert_allclose(u90[:3], [1.9 ** 2 * v, 0, 4.6 ** 2 * v], atol=1e-12)  # ... now along y
    np.testing.assert_allclose(u45[:3], [0.5 * (4.6 ** 2 + 1.9 ** 2) * v, 0.5 * (4.6 ** 2 - 1.9 ** 2) * v,
                                         0.5 * (4.6 ** 2 + 1.9 ** 2) * v], atol=1e-12)
    assert u0[3] == pytest.approx(4.6 * math.sqrt(implied_variance(0.05, beta)))
    assert u0[5] == pytest.approx(math.sqrt(implied_variance(0.03, beta)))  # at cos=1 only sin's sigma counts
    # the yaw sigma propagated through atan2 agrees with a numeric derivative
    c, s = 0.8, 0.5
    off2 = np.array([[0, 0, 0, 0, c, s]])
    vc, vs = implied_variance(0.02, beta), implied_variance(0.03, beta)
    h = 1e-6
    dc = (math.atan2(s, c + h) - math.atan2(s, c - h)) / (2 * h)
    ds = (math.atan2(s + h, c) - math.atan2(s - h, c)) / (2 * h)
    assert box_uncertainty(off2, sig, np.array([[0, 0, 4.6, 1.9, 0]]), beta)[0, 5] == pytest.approx(
        math.sqrt(dc * dc * vc + ds * ds * vs), rel=1e-6)


def test_decode_outputs_threshold_nms_and_normalisation():
    cfg = preset("cpu-small")
    grid = cfg.head_grid()
    a, h, w = cfg.num_anchors, *grid.shape
    obj = torch.full((1, a, h, w), -10.0)
    reg = torch.zeros((1, a, 6, h, w))
    reg[:, :, 4] = 1.0
    log_sigma = torch.full((1, a, 6, h, w), math.log(0.05))
    obj[0, 1, 20, 40] = 3.0   # a strong box
    obj[0, 1, 20, 41] = 2.0   # overlapping neighbour: suppressed
    obj[0, 0, 5, 10] = 1.0    # separate box, made wider than long -> normalised
    reg[0, 0, 3, 5, 10] = math.log(4.0)
    obj[0, 2, 30, 70] = -0.5  # below the 0.5 score threshold
    dets = decode_outputs(HeadOutput(obj, reg, log_sigma), cfg)
    assert len(dets) == 1 and len(dets[0]) == 2
    d = dets[0]
    np.testing.assert_allclose(d.scores, [1 / (1 + math.exp(-3)), 1 / (1 + math.exp(-1))], rtol=1e-6)
    np.testing.assert_allclose(d.boxes[0], [grid.x_m[20], grid.y_m[40], 4.6, 1.9, cfg.anchor_yaws[1]], atol=1e-9)
    np.testing.assert_allclose(d.boxes[1, 2:4], [4 * 1.9, 4.6], atol=1e-9)
    assert d.boxes[1, 4] == pytest.approx(wrap_half_pi(cfg.anchor_yaws[0] + math.pi / 2))
    np.testing.assert_allclose(d.raw_sigmas, 0.05, rtol=1e-6)
    v = implied_variance(0.05, cfg.sl1_beta)
    assert d.uncertainty[1, 3] == pytest.approx(4 * 1.9 * math.sqrt(v))  # sigma_length follows the swap
    assert d.uncertainty[1, 4] == pytest.approx(4.6 * math.sqrt(v))
    assert d.with_scores().shape == (2, 6)
    ablation = decode_outputs(HeadOutput(obj, reg, log_sigma), cfg.replace(use_variance=False))[0]
    assert np.isnan(ablation.uncertainty).all() and len(ablation) == 2


# ----------------------------------------------------------------------------- overfit

def _rect_image(grid: BEVGrid, boxes: np.ndarray, rng) -> np.ndarray:
    """A BEV image with bright filled rectangles (the boxes) on weak noise."""
    img = rng.normal(0, 0.05, grid.shape).astype(np.float32)
    for b in boxes:
        cx, cy, length, w, yaw = b
        ca, sa = math.cos(yaw), math.sin(yaw)
        pts = np.array([[cx + ca * dl * length / 2 - sa * dw * w / 2, cy + sa * dl * length / 2 + ca * dw * w / 2]
                        for dl, dw in ((1, 1), (1, -1), (-1, -1), (-1, 1))])
        r, c = grid.xy_to_rc(pts[:, 0], pts[:, 1])
        cv2.fillPoly(img, [np.round(np.stack([c, r], 1) * 16).astype(np.int32)], 1.0, shift=4)
    return img


def test_tiny_network_overfits_rectangles():
    """The whole chain: k-means anchors, targets, network, loss, decoding, on bright rectangles."""
    torch.manual_seed(1)
    gts = [np.array([[8.3, 2.2, 4.6, 1.9, 0.4], [12.6, -4.1, 4.2, 1.8, -1.0]]),
           np.array([[5.2, -1.3, 4.8, 2.0, 0.8]]),
           np.array([[10.1, 4.4, 4.5, 1.9, -0.2], [4.4, -5.0, 4.6, 1.9, 1.3]]),
           np.array([[13.0, 0.2, 4.4, 1.8, 0.1]])]
    anchors = compute_anchors(np.concatenate(gts))
    cfg = DetectorConfig(name="tiny", x_max=16.0, y_half=8.0, base_channels=8).with_anchors(anchors)
    grid = cfg.bev_grid()
    rng = np.random.default_rng(1)
    x = torch.from_numpy(np.stack([_rect_image(grid, g, rng) for g in gts]))[:, None]
    t = build_targets(gts, anchors, cfg.head_grid())
    net = build_network(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(400):
        parts = detection_loss(net(x), t, cfg)
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
        first = first if first is not None else {k: float(v.detach()) for k, v in parts.items()}
    assert parts["obj"].item() < 0.05 * first["obj"]
    assert parts["sl1"].item() < 0.02 * first["sl1"]
    # Eq. 1 falls towards its floor w0 * 6 * log_sigma_min, reached when every error is zero
    floor = cfg.w0 * 6 * cfg.log_sigma_min
    assert parts["nll"].item() - floor < 0.1 * (first["nll"] - floor)
    net.eval()
    with torch.no_grad():
        dets = decode_outputs(net(x), cfg)
    for g, d in zip(gts, dets, strict=True):
        assert len(d) == len(g)
        iou = rotated_iou(normalize_boxes(g), d.boxes)
        assert (iou.max(axis=1) > 0.5).all()
        assert np.isfinite(d.uncertainty).all() and (d.uncertainty[:, [0, 2, 3, 4, 5]] > 0).all()
