"""LaGSGaussianDepthLoss: torch re-implementation of gsplat's expected-depth render + SGE's L1 loss."""

from __future__ import annotations

import math

import pytest
import torch
from mmdet3d.registry import MODELS

from lags.models.losses import LaGSGaussianDepthLoss

ALPHA_MIN, ALPHA_MAX, T_MIN = 1.0 / 255.0, 0.999, 1e-4


# --------------------------------------------------------------------------- helpers
def _axis_angle_rotation(axis, angle: float) -> torch.Tensor:
    """Rodrigues (float64), independent of the quaternion code under test."""
    k = torch.tensor(axis, dtype=torch.float64)
    k = k / k.norm()
    kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _axis_angle_quat(axis, angle: float) -> list[float]:
    k = torch.tensor(axis, dtype=torch.float64)
    k = k / k.norm()
    return [math.cos(angle / 2), *(math.sin(angle / 2) * k).tolist()]


def _camera(fx, fy, cx, cy, rot, trans):
    """grid2img (4, 4) = [K 0; 0 1] [R t; 0 1] plus its parts, float64."""
    k = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    ext = torch.eye(4, dtype=torch.float64)
    ext[:3, :3], ext[:3, 3] = rot, torch.tensor(trans, dtype=torch.float64)
    intr = torch.eye(4, dtype=torch.float64)
    intr[:3, :3] = k
    return intr @ ext, (k, rot, torch.tensor(trans, dtype=torch.float64))


def _scene():
    """Two cameras (one rotated) and 7 Gaussians: overlapping, opaque stacks (alpha clamp and
    transmittance stop), one partly off-screen, one behind the camera, one below 1/255 opacity."""
    cam0, parts0 = _camera(40.0, 42.0, 31.0, 23.0, torch.eye(3, dtype=torch.float64), [0.0, 0.0, 0.0])
    rot1 = _axis_angle_rotation([0.2, 1.0, 0.1], 0.3)
    cam1, parts1 = _camera(38.0, 38.0, 30.0, 25.0, rot1, [0.5, -0.2, 0.3])
    means = torch.tensor(
        [
            [0.0, 0.0, 10.0],
            [0.6, -0.3, 12.0],
            [0.05, 0.02, 8.0],  # opaque stack at the image centre
            [0.0, 0.0, 9.0],
            [6.0, 1.0, 7.0],  # near the right edge / partly off-screen
            [0.0, 0.0, -5.0],  # behind camera 0
            [-1.0, 0.5, 11.0],  # opacity below 1/255
        ],
        dtype=torch.float64,
    )
    scales = torch.tensor(
        [
            [0.5, 0.3, 0.4],
            [1.0, 0.6, 0.2],
            [0.4, 0.4, 0.4],
            [0.5, 0.5, 0.5],
            [1.5, 0.7, 0.5],
            [1, 1, 1],
            [1, 1, 1],
        ],
        dtype=torch.float64,
    )
    quats = [
        _axis_angle_quat([0, 0, 1], 0.7),
        _axis_angle_quat([1, 1, 0], -0.4),
        _axis_angle_quat([1, 0, 0], 0.0),
        _axis_angle_quat([0, 1, 1], 1.1),
        _axis_angle_quat([1, 2, 3], 0.5),
        _axis_angle_quat([0, 0, 1], 0.0),
        _axis_angle_quat([0, 0, 1], 0.0),
    ]
    rotations = torch.tensor(quats, dtype=torch.float64)
    rotations[1] *= 2.5  # non-unit quaternion: normalised by the renderer
    opacities = torch.tensor([0.7, 0.5, 0.995, 0.99, 0.8, 0.9, 0.003], dtype=torch.float64)
    grid2img = torch.stack((cam0, cam1))
    return means, scales, rotations, opacities, grid2img, [parts0, parts1]


def _reference_render(means, scales, rotations, opacities, parts, hw, scale, eps2d=0.3, near=0.01):
    """Per-pixel float64 hand loop in the camera frame, with gsplat's projection formulas."""
    h, w = hw
    depth = torch.zeros(len(parts), h, w, dtype=torch.float64)
    alpha = torch.zeros(len(parts), h, w, dtype=torch.float64)
    stops = 0
    for n, (k, rot_cam, trans) in enumerate(parts):
        fx, fy, cx, cy = (float(v) * scale for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
        splats = []
        for i in range(means.shape[0]):
            if opacities[i] < ALPHA_MIN:
                continue
            pc = rot_cam @ means[i] + trans
            x, y, z = pc.tolist()
            if z <= near:
                continue
            q = rotations[i] / rotations[i].norm()
            qw, qx, qy, qz = q.tolist()
            # rotation from the quaternion via the axis-angle it encodes (Rodrigues)
            ang = 2 * math.acos(max(-1.0, min(1.0, qw)))
            axis = [qx, qy, qz] if ang > 1e-12 else [0.0, 0.0, 1.0]
            rot_g = _axis_angle_rotation(axis, ang)
            cov_w = rot_g @ torch.diag(scales[i] ** 2) @ rot_g.T
            cov_c = rot_cam @ cov_w @ rot_cam.T
            tan_x, tan_y = 0.5 * w / fx, 0.5 * h / fy
            lxp, lxn = (w - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
            lyp, lyn = (h - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
            tx = z * min(lxp, max(-lxn, x / z))
            ty = z * min(lyp, max(-lyn, y / z))
            jac = torch.tensor(
                [[fx / z, 0, -fx * tx / z**2], [0, fy / z, -fy * ty / z**2]], dtype=torch.float64
            )
            cov2 = jac @ cov_c @ jac.T + eps2d * torch.eye(2, dtype=torch.float64)
            splats.append((z, fx * x / z + cx, fy * y / z + cy, torch.linalg.inv(cov2), float(opacities[i])))
        splats.sort(key=lambda s: s[0])
        for r in range(h):
            for c in range(w):
                p = torch.tensor([c + 0.5, r + 0.5], dtype=torch.float64)
                trans_t, d_acc, a_acc = 1.0, 0.0, 0.0
                for z, u, v, conic, op in splats:
                    d = torch.tensor([u, v], dtype=torch.float64) - p
                    a = min(ALPHA_MAX, op * math.exp(-0.5 * float(d @ conic @ d)))
                    if a < ALPHA_MIN:
                        continue
                    nxt = trans_t * (1 - a)
                    if nxt <= T_MIN:
                        stops += 1
                        break
                    d_acc += a * trans_t * z
                    a_acc += a * trans_t
                    trans_t = nxt
                alpha[n, r, c] = a_acc
                depth[n, r, c] = d_acc / max(a_acc, 1e-10)
    return depth, alpha, stops


def _render(loss, means, scales, rotations, opacities, grid2img, img_hw):
    proj = grid2img[:, :3, :] * grid2img.new_tensor([1 / loss.pool, 1 / loss.pool, 1.0]).view(1, 3, 1)
    return loss.render(means, scales, rotations, opacities, proj, loss.render_hw(img_hw))


# --------------------------------------------------------------------------- renderer
def test_render_matches_per_pixel_reference_float64():
    means, scales, rotations, opacities, grid2img, parts = _scene()
    loss = LaGSGaussianDepthLoss(render_scale=0.5, tile_size=8)
    img_hw = (48, 62)  # render 24 x 31: partial tiles on both axes
    depth, alpha = _render(loss, means, scales, rotations, opacities, grid2img, img_hw)
    ref_depth, ref_alpha, stops = _reference_render(means, scales, rotations, opacities, parts, (24, 31), 0.5)
    assert stops > 0  # the transmittance stop is exercised
    assert (ref_alpha > ALPHA_MAX - 1e-9).any() or (alpha > 0.99).any()
    torch.testing.assert_close(alpha, ref_alpha, rtol=0, atol=1e-10)
    torch.testing.assert_close(depth, ref_depth, rtol=0, atol=1e-9)
    assert depth.dtype == torch.float64 and depth.shape == (2, 24, 31)


def test_render_independent_of_tiles_and_chunks():
    means, scales, rotations, opacities, grid2img, _ = _scene()
    outs = []
    for tile, chunk in ((16, 2**22), (4, 2**22), (5, 64), (1, 1)):
        loss = LaGSGaussianDepthLoss(render_scale=0.5, tile_size=tile, chunk_elements=chunk)
        outs.append(_render(loss, means, scales, rotations, opacities, grid2img, (48, 62)))
    for depth, alpha in outs[1:]:
        torch.testing.assert_close(depth, outs[0][0], rtol=0, atol=1e-12)
        torch.testing.assert_close(alpha, outs[0][1], rtol=0, atol=1e-12)


def test_single_gaussian_hand_case():
    # One opaque Gaussian (opacity 1 -> alpha clamped to 0.999) centred on render pixel (5, 7).
    loss = LaGSGaussianDepthLoss(render_scale=1.0)
    cam, _ = _camera(20.0, 20.0, 7.5, 5.5, torch.eye(3, dtype=torch.float64), [0.0, 0.0, 0.0])
    means = torch.tensor([[0.0, 0.0, 6.0]], dtype=torch.float64)  # on the axis: (u, v) = (7.5, 5.5)
    scales = torch.full((1, 3), 0.3, dtype=torch.float64)
    rot = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    depth, alpha = loss.render(
        means, scales, rot, torch.ones(1, dtype=torch.float64), cam[None, :3], (11, 15)
    )
    assert float(alpha[0, 5, 7]) == pytest.approx(0.999, abs=1e-15)
    assert float(depth[0, 5, 7]) == pytest.approx(6.0, abs=1e-12)
    # neighbour (5, 8): 1 px in u; S = (20 * 0.3 / 6)^2 + 0.3 = 1.3 on both axes (isotropic).
    assert float(alpha[0, 5, 8]) == pytest.approx(min(0.999, math.exp(-0.5 / 1.3)), abs=1e-12)
    # every hit pixel carries the splat's depth; far pixels stay empty
    hit = alpha > 0
    torch.testing.assert_close(depth[hit], torch.full_like(depth[hit], 6.0))
    assert float(alpha[0, 0, 0]) == 0.0 and float(depth[0, 0, 0]) == 0.0


def _ray_march(means, scales, rotations, opacities, parts, hw, scale):
    """Exact 3-D reference: each Gaussian's peak response along the pixel's ray (closed form
    minimum of the Mahalanobis distance), composited front to back by camera depth."""
    h, w = hw
    depth = torch.zeros(len(parts), h, w, dtype=torch.float64)
    alpha = torch.zeros(len(parts), h, w, dtype=torch.float64)
    for n, (k, rot_cam, trans) in enumerate(parts):
        ks = k.clone()
        ks[:2] *= scale
        kinv = torch.linalg.inv(ks)
        gs = []
        for i in range(means.shape[0]):
            mu = rot_cam @ means[i] + trans
            q = rotations[i] / rotations[i].norm()
            ang = 2 * math.acos(max(-1.0, min(1.0, float(q[0]))))
            rot_g = _axis_angle_rotation(q[1:].tolist() if ang > 1e-12 else [0, 0, 1], ang)
            prec = torch.linalg.inv(rot_cam @ rot_g @ torch.diag(scales[i] ** 2) @ rot_g.T @ rot_cam.T)
            gs.append((float(mu[2]), mu, prec, float(opacities[i])))
        gs.sort(key=lambda g: g[0])
        for r in range(h):
            for c in range(w):
                ray = kinv @ torch.tensor([c + 0.5, r + 0.5, 1.0], dtype=torch.float64)
                trans_t, d_acc, a_acc = 1.0, 0.0, 0.0
                for z, mu, prec, op in gs:
                    m2 = float(mu @ prec @ mu - (ray @ prec @ mu) ** 2 / (ray @ prec @ ray))
                    a = op * math.exp(-0.5 * m2)
                    if a < ALPHA_MIN:
                        continue
                    d_acc += a * trans_t * z
                    a_acc += a * trans_t
                    trans_t *= 1 - a
                alpha[n, r, c], depth[n, r, c] = a_acc, d_acc / max(a_acc, 1e-10)
    return depth, alpha


def test_ewa_splat_matches_3d_ray_march_for_small_gaussians():
    # Without the 2-D blur, the EWA splat is the first-order (local affine) approximation of the
    # exact peak response along each ray; for Gaussians small against their distance they agree.
    cam, parts = _camera(150.0, 150.0, 40.0, 30.0, _axis_angle_rotation([0.3, 1, 0], 0.1), [0.2, 0.1, 0.0])
    means = torch.tensor(
        [[0.0, 0.0, 10.0], [0.6, -0.3, 12.0], [0.05, 0.4, 8.0], [-0.8, 0.2, 9.0]], dtype=torch.float64
    )
    scales = torch.tensor(
        [[0.3, 0.2, 0.25], [0.4, 0.3, 0.2], [0.2, 0.2, 0.2], [0.25, 0.3, 0.2]], dtype=torch.float64
    )
    rotations = torch.tensor(
        [
            _axis_angle_quat(a, t)
            for a, t in (([0, 0, 1], 0.7), ([1, 1, 0], -0.4), ([1, 0, 0], 0.2), ([0, 1, 1], 1.1))
        ],
        dtype=torch.float64,
    )
    opacities = torch.tensor([0.6, 0.5, 0.7, 0.4], dtype=torch.float64)
    loss = LaGSGaussianDepthLoss(render_scale=0.5, eps2d=0.0)
    depth, alpha = _render(loss, means, scales, rotations, opacities, cam[None], (120, 160))
    ref_depth, ref_alpha = _ray_march(means, scales, rotations, opacities, [parts], (60, 80), 0.5)
    core = (ref_alpha > 0.05) & (alpha > 0.05)
    assert core.sum() > 20
    # measured: alpha within 0.0054, depth within 0.044 m (mean 0.0035 m) at 8-12 m
    assert float((alpha - ref_alpha).abs().max()) < 0.01
    err = (depth - ref_depth)[core].abs()
    assert float(err.max()) < 0.1 and float(err.mean()) < 0.01


# --------------------------------------------------------------------------- target and loss
def test_target_min_pools_lidar_depth():
    loss = LaGSGaussianDepthLoss(render_scale=0.5)
    gt = torch.tensor(
        [[0.0, 12.0, 0.0, 0.0, 7.0], [15.0, 0.0, 0.0, 0.0, 0.0], [3.0, 2.0, 0.0, 0.0, 0.0]],
        dtype=torch.float64,
    ).view(1, 1, 3, 5)
    want = torch.tensor(
        [[12.0, 0.0, 7.0], [2.0, 0.0, 0.0]], dtype=torch.float64
    )  # 0 = no return; ceil blocks
    torch.testing.assert_close(loss.target_depth(gt)[0, 0], want)
    assert loss.render_hw((3, 5)) == (2, 3)


def _loss_case(dtype=torch.float64):
    means, scales, rotations, opacities, grid2img, _ = _scene()
    return [x.to(dtype).unsqueeze(0) for x in (means, scales, rotations, opacities, grid2img)]


def _hand_loss(depth, alpha, gt, pool, alpha_threshold, lo, hi):
    total, count = 0.0, 0
    ncam, h, w = depth.shape
    for n in range(ncam):
        for r in range(h):
            for c in range(w):
                block = gt[n, r * pool : (r + 1) * pool, c * pool : (c + 1) * pool].flatten().tolist()
                ret = [d for d in block if d > 0]
                tgt = min(ret) if ret else 0.0
                if alpha[n, r, c] > alpha_threshold and lo < tgt < hi:
                    total += abs(float(depth[n, r, c]) - tgt)
                    count += 1
    return total / max(count, 1), count


@pytest.mark.parametrize('alpha_threshold', [1e-5, 0.5])
def test_loss_validity_rules_by_hand(alpha_threshold):
    means, scales, rotations, opacities, grid2img = _loss_case()
    img_hw = (48, 62)
    g = torch.Generator().manual_seed(3)
    gt = torch.rand(1, 2, *img_hw, generator=g, dtype=torch.float64) * 70.0  # some < 1, some > 60
    gt[torch.rand(gt.shape, generator=g) < 0.5] = 0.0  # no returns
    gt[0, 0, :4, :4] = 0.0  # a block with no return at all
    gt[0, 0, 4:8, 4:8] = 0.5  # a block with returns all too close
    loss = LaGSGaussianDepthLoss(render_scale=0.25, alpha_threshold=alpha_threshold, loss_weight=2.0)
    depth, alpha = _render(loss, means[0], scales[0], rotations[0], opacities[0], grid2img[0], img_hw)
    want, count = _hand_loss(depth, alpha, gt[0], 4, alpha_threshold, 1.0, 60.0)
    assert count > 5
    got = loss(means, scales, rotations, opacities, grid2img, img_hw, gt)
    assert float(got) == pytest.approx(2.0 * want, rel=1e-12)
    # pixels without alpha are ignored even with a valid target; so are out-of-range targets
    assert (alpha <= alpha_threshold).any()


def test_zero_loss_for_a_perfect_target_and_no_valid_pixel():
    means, scales, rotations, opacities, grid2img = _loss_case()
    img_hw = (48, 62)
    loss = LaGSGaussianDepthLoss()
    depth, alpha = _render(loss, means[0], scales[0], rotations[0], opacities[0], grid2img[0], img_hw)
    gt = depth.repeat_interleave(4, 1).repeat_interleave(4, 2)[:, : img_hw[0], : img_hw[1]]
    gt = torch.where(gt > 0, gt, torch.zeros_like(gt)).unsqueeze(0)
    out = loss(means, scales, rotations, opacities, grid2img, img_hw, gt)
    assert float(out) == 0.0
    means.requires_grad_(True)
    empty = loss(means, scales, rotations, opacities, grid2img, img_hw, torch.zeros_like(gt))
    assert float(empty.detach()) == 0.0
    empty.backward()
    assert means.grad is not None and float(means.grad.abs().sum()) == 0.0


def test_gradients_flow_float32():
    means, scales, rotations, opacities, grid2img = _loss_case(torch.float32)
    params = [t.requires_grad_(True) for t in (means, scales, rotations, opacities)]
    gt = torch.full((1, 2, 48, 62), 30.0)
    loss = LaGSGaussianDepthLoss(chunk_elements=512)  # several checkpointed runs
    out = loss(means, scales, rotations, opacities, grid2img, (48, 62), gt)
    assert out.dtype == torch.float32 and float(out.detach()) > 0
    out.backward()
    for name, p in zip(('means', 'scales', 'rotations', 'opacities'), params):
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad[0, :5].abs().sum()) > 0, name  # the visible Gaussians get gradient
    assert float(opacities.grad[0, 6]) == 0.0  # below 1/255: culled


def test_gradcheck_float64():
    # Smooth regime for finite differences: tiny alpha floor / transmittance floor (their jumps
    # become ~1e-12), no alpha clamp, targets valid only where alpha is large.
    means, scales, rotations, opacities, grid2img = _loss_case()
    sel = [0, 1, 3]
    means, scales, rotations = means[:, sel], scales[:, sel], rotations[:, sel]
    opacities = torch.tensor([[0.6, 0.5, 0.7]], dtype=torch.float64)
    loss = LaGSGaussianDepthLoss(
        render_scale=0.5, min_alpha=1e-12, min_transmittance=1e-14, tile_size=4, chunk_elements=256
    )
    img_hw = (16, 20)
    proj = grid2img[0, :1, :3] * grid2img.new_tensor([0.5, 0.5, 1.0]).view(1, 3, 1)
    _, alpha = loss.render(means[0], scales[0], rotations[0], opacities[0], proj, (8, 10))
    gt = torch.where(alpha > 0.2, torch.full_like(alpha, 30.0), torch.zeros_like(alpha))
    gt = gt.repeat_interleave(2, 1).repeat_interleave(2, 2).unsqueeze(0)

    def fn(m, s, q, o):
        return loss(m, s, q, o, grid2img[:, :1], img_hw, gt)

    inputs = [t.clone().requires_grad_(True) for t in (means, scales, rotations, opacities)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6)


def test_registry_defaults_and_bad_inputs():
    loss = MODELS.build(dict(type='LaGSGaussianDepthLoss'))
    assert loss.loss_weight == 1.0 and loss.render_scale == 0.25 and loss.pool == 4
    assert loss.alpha_threshold == 1e-5 and loss.depth_range == (1.0, 60.0)
    assert loss.max_alpha == 0.999 and loss.min_alpha == pytest.approx(1 / 255) and loss.eps2d == 0.3
    with pytest.raises(ValueError, match='render_scale'):
        LaGSGaussianDepthLoss(render_scale=0.3)
    with pytest.raises(ValueError, match='depth_range'):
        LaGSGaussianDepthLoss(depth_range=(60.0, 1.0))
    means, scales, rotations, opacities, grid2img = _loss_case()
    with pytest.raises(ValueError, match='gt_depth'):
        loss(means, scales, rotations, opacities, grid2img, (48, 62), torch.zeros(1, 2, 40, 62))
    with pytest.raises(ValueError, match='scales'):
        loss(means, scales[:, :3], rotations, opacities, grid2img, (48, 62), torch.zeros(1, 2, 48, 62))
    with pytest.raises(ValueError, match='grid2img'):
        loss(means, scales, rotations, opacities, grid2img[0], (48, 62), torch.zeros(1, 2, 48, 62))
