"""SGE's depth-rendering loss: expected depth splatted from the 3-D Gaussians, L1 to LiDAR depth.

The release renders the decoded fine Gaussians with gsplat's rasterizer in expected-depth mode.
gsplat is a CUDA-only extension, and this plugin must train and test on CPU, so the renderer is
re-implemented here in plain, differentiable torch (any device) following the rasterizer's
published rules (EWA projection, blur, alpha clamps, front-to-back compositing, early stop).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from mmdet3d.registry import MODELS
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ...ops.gaussian_splat import quaternion_to_rotation


def _tile_chunks(counts: list[int], pixels_per_tile: int, budget: int) -> list[tuple[int, int, int]]:
    """Greedy ``(start, stop, K)`` runs of count-sorted tiles, ``(stop - start) * K * px <= budget``."""
    chunks, start, n = [], 0, len(counts)
    while start < n:
        k = max(counts[start], 1)
        stop = start + 1
        while stop < n and (stop + 1 - start) * max(counts[stop], k) * pixels_per_tile <= budget:
            k = max(counts[stop], k)
            stop += 1
        chunks.append((start, stop, k))
        start = stop
    return chunks


def _composite(
    u: Tensor,
    v: Tensor,
    conic: Tensor,
    opac: Tensor,
    depth: Tensor,
    px: Tensor,
    py: Tensor,
    min_alpha: float,
    max_alpha: float,
    min_transmittance: float,
) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of K depth-sorted splats over the pixels of a run of tiles.

    Args:
        u, v, opac, depth: (T, K) splat centre (render pixels), opacity, camera depth (m); padded
            slots have opacity 0. conic: (T, K, 3) inverse 2-D covariance (a, b, c).
        px, py: (T, Q) pixel-centre coordinates of each tile's Q pixels.

    Returns:
        ``sum_i w_i z_i`` and ``sum_i w_i`` per pixel, (T, Q) each.
    """
    dx = u.unsqueeze(-1) - px.unsqueeze(1)  # (T, K, Q)
    dy = v.unsqueeze(-1) - py.unsqueeze(1)
    a, b, c = (t.unsqueeze(-1) for t in conic.unbind(-1))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opac.unsqueeze(-1) * torch.exp(-sigma), max=max_alpha)
    alpha = torch.where(alpha >= min_alpha, alpha, torch.zeros_like(alpha))
    trans_after = torch.cumprod(1.0 - alpha, dim=1)  # > 0: 1 - alpha >= 1 - max_alpha
    # gsplat stops a pixel at the first splat that would take its transmittance to <= the floor
    # (that splat is not added); the transmittance only decreases, so "kept" is a prefix.
    kept = trans_after > min_transmittance
    trans_before = torch.cat((torch.ones_like(trans_after[:, :1]), trans_after[:, :-1]), 1)
    weight = torch.where(kept, alpha * trans_before, torch.zeros_like(alpha))
    return (weight * depth.unsqueeze(-1)).sum(1), weight.sum(1)


@MODELS.register_module()
class LaGSGaussianDepthLoss(nn.Module):
    """L1 between the expected depth rendered from 3-D Gaussians and min-pooled LiDAR depth (SGE).

    **Renderer** (gsplat ``rasterization(..., render_mode='ED')``, classic mode, re-implemented in
    torch because gsplat only runs on CUDA). Per camera, at ``render_scale`` of the augmented
    image (the projection's pixel rows scaled by ``render_scale``; render pixel ``(i, j)`` has its
    centre at ``(j + 0.5, i + 0.5)``):

    1. ``z`` = camera depth of each mean (row 2 of ``grid2img``); splats with ``z`` outside
       ``(near_plane, far_plane)`` or opacity ``< min_alpha`` are culled.
    2. EWA: ``S = J Sigma J^T + eps2d * I`` with ``Sigma = R diag(s)^2 R^T`` and ``J`` the
       Jacobian of the perspective projection at the mean, whose image position is clamped to
       ``[-0.15, 1.15]`` of the render size (gsplat's ``1.3 * tan(fov / 2)`` guard band).
    3. Per pixel, splats sorted by ``z``: ``alpha_i = min(max_alpha, o_i exp(-0.5 d^T S^-1 d))``,
       skipped when ``alpha_i < min_alpha``; ``w_i = alpha_i prod_{j<i} (1 - alpha_j)``; the pixel
       stops at the first splat that would bring its transmittance to ``<= min_transmittance``.
    4. ``alpha = sum_i w_i``, ``depth = sum_i w_i z_i / max(alpha, 1e-10)``.

    Per-pixel rule vs gsplat: gsplat evaluates every pixel of the 16-px tiles touched by a splat's
    bounding box (opacity-aware extent ``min(3.33, sqrt(2 ln(o / min_alpha)))`` sigma); every pixel
    with ``alpha >= min_alpha`` lies in that box when ``o <= 1``, so the rule above is the same
    render, and ours does not depend on the tile size (a performance knob only). (Older gsplat
    releases bound splats by 3 sigma of the major axis instead, which drops some faint tail
    pixels tile-dependently.) The rasterizer settings other than ``render_scale`` are gsplat's
    defaults: the design brief names no other argument of the release's call.

    **Target**: ``gt_depth`` (metres along the camera ``z``, 0 = no return) min-pooled over
    ``1 / render_scale`` pixel blocks (the closest return; a block with none is 0). Valid where
    ``alpha > alpha_threshold`` and ``depth_range[0] < target < depth_range[1]``.

    **Loss**: ``loss_weight * sum_valid |depth - target| / max(1, #valid)``, counted over the whole
    batch. With no valid pixel it is an exact 0 that still carries a (zero) gradient.

    **Cost** (pure torch): the image is cut into ``tile_size``-px tiles; each tile composites the
    depth-sorted splats whose boxes touch it, tiles grouped into runs of at most
    ``chunk_elements`` (splat, pixel) pairs, each run gradient-checkpointed so backward memory
    stays bounded (the forward is recomputed once in backward). Work ~ sum over splats of
    (touched tiles x tile_size^2). Measured at the release's size (8192 Gaussians, 6 cameras,
    800 x 320 images -> 200 x 80 renders, scales 0.1-0.8 m, 1 CPU thread): ~0.5 s forward,
    ~1.5 s backward, ~1.4 GB peak RSS (process total).

    Args:
        loss_weight: weight of the loss (release: 1.0).
        render_scale: render resolution / augmented image resolution; ``1 / render_scale`` must be
            an integer (release: 0.25).
        alpha_threshold: minimum accumulated alpha of a valid pixel (release: 1e-5).
        depth_range: open interval of valid target depths in metres (release: (1, 60)).
        eps2d: pixel^2 added to the 2-D covariance diagonal (gsplat default 0.3).
        near_plane, far_plane: depth culling in metres (gsplat defaults 0.01, 1e10).
        min_alpha: splat alphas below this are skipped (gsplat 1/255).
        max_alpha: alpha clamp (gsplat 0.999).
        min_transmittance: transmittance floor ending a pixel (gsplat 1e-4).
        tile_size: tile edge in render pixels (8; fastest on CPU at the release's size).
        chunk_elements: (splat, pixel) pairs per gradient-checkpointed run (2**22).
    """

    def __init__(
        self,
        loss_weight: float = 1.0,
        render_scale: float = 0.25,
        alpha_threshold: float = 1e-5,
        depth_range: Sequence[float] = (1.0, 60.0),
        eps2d: float = 0.3,
        near_plane: float = 0.01,
        far_plane: float = 1e10,
        min_alpha: float = 1.0 / 255.0,
        max_alpha: float = 0.999,
        min_transmittance: float = 1e-4,
        tile_size: int = 8,
        chunk_elements: int = 2**22,
    ) -> None:
        super().__init__()
        if not 0 < render_scale <= 1:
            raise ValueError(f'LaGSGaussianDepthLoss: render_scale must lie in (0, 1], got {render_scale}')
        factor = round(1.0 / render_scale)
        if abs(factor * render_scale - 1.0) > 1e-6:
            raise ValueError(
                f'LaGSGaussianDepthLoss: 1 / render_scale must be an integer (min-pooling blocks), '
                f'got render_scale={render_scale}'
            )
        if len(depth_range) != 2 or not depth_range[0] < depth_range[1]:
            raise ValueError(f'LaGSGaussianDepthLoss: depth_range must be (min, max), got {depth_range}')
        if not 0 < min_alpha < max_alpha < 1:
            raise ValueError(
                f'LaGSGaussianDepthLoss: need 0 < min_alpha < max_alpha < 1, got {min_alpha}, {max_alpha}'
            )
        if not 0 <= near_plane < far_plane:
            raise ValueError(
                f'LaGSGaussianDepthLoss: need 0 <= near_plane < far_plane, got {near_plane}, {far_plane}'
            )
        if int(tile_size) != tile_size or tile_size < 1 or chunk_elements < 1:
            raise ValueError(
                f'LaGSGaussianDepthLoss: bad tile_size={tile_size} / chunk_elements={chunk_elements}'
            )
        self.loss_weight = float(loss_weight)
        self.render_scale = float(render_scale)
        self.pool = factor
        self.alpha_threshold = float(alpha_threshold)
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.eps2d = float(eps2d)
        self.near_plane = float(near_plane)
        self.far_plane = float(far_plane)
        self.min_alpha = float(min_alpha)
        self.max_alpha = float(max_alpha)
        self.min_transmittance = float(min_transmittance)
        self.tile_size = int(tile_size)
        self.chunk_elements = int(chunk_elements)

    # ------------------------------------------------------------------ target
    def render_hw(self, img_hw: Sequence[int]) -> tuple[int, int]:
        """Render size ``ceil((H, W) * render_scale)`` of an ``img_hw`` image."""
        return math.ceil(int(img_hw[0]) / self.pool), math.ceil(int(img_hw[1]) / self.pool)

    def target_depth(self, gt_depth: Tensor) -> Tensor:
        """``(B, N, H, W)`` LiDAR depth (0 = none) -> ``(B, N, h, w)`` closest return per block (0 = none)."""
        if gt_depth.dim() != 4:
            raise ValueError(f'gt_depth must have shape (B, N, H, W), got {tuple(gt_depth.shape)}')
        d = gt_depth.float() if gt_depth.dtype != torch.float64 else gt_depth
        inf = torch.full_like(d, float('inf'))
        d = torch.where(torch.isfinite(d) & (d > 0), d, inf)
        if self.pool > 1:
            bsz, ncam, height, width = d.shape
            d = -F.max_pool2d(-d.reshape(bsz * ncam, 1, height, width), self.pool, ceil_mode=True)
            d = d.reshape(bsz, ncam, *d.shape[-2:])
        return torch.where(torch.isinf(d), torch.zeros_like(d), d)

    # ---------------------------------------------------------------- renderer
    def project(
        self, gaussians: Sequence[Tensor], proj: Tensor, hw: Sequence[int]
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """EWA projection of P Gaussians into N render views.

        Args:
            gaussians: (means (P, 3) m, scales (P, 3) m (standard deviations), rotations (P, 4)
                (w, x, y, z), opacities (P,)); proj (N, 3, 4) grid -> render pixels; hw: render (h, w).

        Returns:
            u, v (N, P) render pixels; z (N, P) m; conic (N, P, 3) = (a, b, c) of ``S^-1``;
            radius (N, P, 2) box half-extent in pixels (x, y); alive (N, P) bool.
        """
        means, scales, rotations, opacities = gaussians
        h, w = int(hw[0]), int(hw[1])
        p_h = torch.cat((means, torch.ones_like(means[:, :1])), 1)  # (P, 4)
        q = torch.einsum('nij,pj->npi', proj, p_h)  # (N, P, 3)
        z = q[..., 2]
        z_safe = torch.where(z > self.near_plane, z, torch.ones_like(z))
        u, v = q[..., 0] / z_safe, q[..., 1] / z_safe
        # Jacobian of (u, v) w.r.t. the grid-frame point: (row_k - uv_k * row_2) / z, with the
        # image position clamped to gsplat's guard band (only affects splats off screen).
        uc = u.clamp(-0.15 * w, 1.15 * w)
        vc = v.clamp(-0.15 * h, 1.15 * h)
        row0, row1, row2 = proj[:, 0, :3], proj[:, 1, :3], proj[:, 2, :3]  # (N, 3)
        j0 = (row0.unsqueeze(1) - uc.unsqueeze(-1) * row2.unsqueeze(1)) / z_safe.unsqueeze(-1)
        j1 = (row1.unsqueeze(1) - vc.unsqueeze(-1) * row2.unsqueeze(1)) / z_safe.unsqueeze(-1)
        jac = torch.stack((j0, j1), -2)  # (N, P, 2, 3)
        rot = quaternion_to_rotation(rotations)  # (P, 3, 3)
        m = rot * scales.unsqueeze(-2)  # R diag(s): Sigma = m m^T
        jm = jac @ m.unsqueeze(0)  # (N, P, 2, 3)
        cov2d = jm @ jm.transpose(-1, -2)
        a = cov2d[..., 0, 0] + self.eps2d
        b = cov2d[..., 0, 1]
        c = cov2d[..., 1, 1] + self.eps2d
        det = a * c - b * b
        det_safe = torch.where(det > 0, det, torch.ones_like(det))
        conic = torch.stack((c / det_safe, -b / det_safe, a / det_safe), -1)
        opac = opacities.unsqueeze(0).expand_as(z)
        with torch.no_grad():
            # Box holding every pixel with alpha >= min_alpha: Mahalanobis radius
            # sqrt(2 ln(o / min_alpha)), x / y extents k sqrt(S_xx), k sqrt(S_yy).
            k = torch.sqrt(2.0 * torch.log(opac.clamp(min=self.min_alpha) / self.min_alpha))
            # (+1e-3 px: a conservative margin so rounding never drops a pixel on the box edge)
            radius = torch.stack((k * a.sqrt(), k * c.sqrt()), -1) + 1e-3
            alive = (z > self.near_plane) & (z < self.far_plane) & (det > 0) & (opac >= self.min_alpha)
            alive &= (u + radius[..., 0] > 0) & (u - radius[..., 0] < w)
            alive &= (v + radius[..., 1] > 0) & (v - radius[..., 1] < h)
        return u, v, z, conic, radius, alive

    def render(
        self,
        means: Tensor,
        scales: Tensor,
        rotations: Tensor,
        opacities: Tensor,
        proj: Tensor,
        hw: Sequence[int],
    ) -> tuple[Tensor, Tensor]:
        """Expected depth and accumulated alpha of P Gaussians in N views.

        Args: means, scales, rotations, opacities, proj, hw: as :meth:`project` (``gaussians`` there;
            proj maps the grid frame to *render* pixels).

        Returns:
            depth (N, h, w) metres (0 where nothing is hit), alpha (N, h, w) in [0, 1).
        """
        h, w = int(hw[0]), int(hw[1])
        ncam, npts = proj.shape[0], means.shape[0]
        u, v, z, conic, radius, alive = self.project((means, scales, rotations, opacities), proj, hw)
        t = self.tile_size
        tiles_y, tiles_x = math.ceil(h / t), math.ceil(w / t)
        num_tiles = tiles_y * tiles_x
        dev = means.device
        with torch.no_grad():
            # Tile range of each splat's box over pixel centres j + 0.5.
            x0 = torch.floor((u - radius[..., 0] - 0.5) / t).clamp(0, tiles_x - 1).long()
            x1 = torch.floor((u + radius[..., 0] - 0.5) / t).clamp(0, tiles_x - 1).long()
            y0 = torch.floor((v - radius[..., 1] - 0.5) / t).clamp(0, tiles_y - 1).long()
            y1 = torch.floor((v + radius[..., 1] - 0.5) / t).clamp(0, tiles_y - 1).long()
            nx, ny = x1 - x0 + 1, y1 - y0 + 1
            cnt = torch.where(alive, nx * ny, torch.zeros_like(nx)).flatten()  # (N*P,)
            # Depth rank per view (front to back) so that a stable key sort orders each tile.
            order = torch.argsort(torch.where(alive, z, torch.full_like(z, float('inf'))), dim=1, stable=True)
            rank = torch.empty_like(order)
            rank.scatter_(1, order, torch.arange(npts, device=dev).expand(ncam, npts).contiguous())
            splat = torch.repeat_interleave(torch.arange(ncam * npts, device=dev), cnt)
            first = torch.cumsum(cnt, 0) - cnt
            local = torch.arange(splat.numel(), device=dev) - first[splat]
            nxf, x0f, y0f = nx.flatten()[splat], x0.flatten()[splat], y0.flatten()[splat]
            tile = (y0f + local // nxf) * tiles_x + (x0f + local % nxf)
            view = splat // npts
            key = (view * num_tiles + tile) * npts + rank.flatten()[splat]
            key, perm = torch.sort(key)
            splat = splat[perm]
            tile_global = key // npts  # view * num_tiles + tile
            per_tile = torch.bincount(tile_global, minlength=ncam * num_tiles)
            tile_start = torch.cumsum(per_tile, 0) - per_tile
            tile_order = torch.argsort(per_tile, stable=True)
            counts = per_tile[tile_order].tolist()

        flat_u, flat_v, flat_z = u.flatten(), v.flatten(), z.flatten()
        flat_conic = conic.flatten(0, 1)
        flat_opac = opacities.unsqueeze(0).expand(ncam, npts).flatten()
        iy, ix = torch.meshgrid(torch.arange(t, device=dev), torch.arange(t, device=dev), indexing='ij')
        iy, ix = iy.flatten(), ix.flatten()
        depth_acc = means.new_zeros(ncam * num_tiles, t * t)
        alpha_acc = means.new_zeros(ncam * num_tiles, t * t)
        first_nonempty = next((i for i, n in enumerate(counts) if n > 0), len(counts))
        for start, stop, kmax in _tile_chunks(counts[first_nonempty:], t * t, self.chunk_elements):
            tiles = tile_order[first_nonempty + start : first_nonempty + stop]
            with torch.no_grad():
                slot = torch.arange(kmax, device=dev)
                pos = tile_start[tiles].unsqueeze(1) + slot  # (T, K)
                valid = slot < per_tile[tiles].unsqueeze(1)
                idx = splat[pos.clamp(max=max(splat.numel() - 1, 0))]
                local_tile = tiles % num_tiles
                px = ((local_tile % tiles_x) * t).unsqueeze(1) + ix + 0.5  # (T, Q)
                py = ((local_tile // tiles_x) * t).unsqueeze(1) + iy + 0.5
            gu, gv, gz, gc = flat_u[idx], flat_v[idx], flat_z[idx], flat_conic[idx]
            go = torch.where(valid, flat_opac[idx], torch.zeros_like(flat_opac[idx]))
            args = (gu, gv, gc, go, gz, px.to(gu.dtype), py.to(gu.dtype))
            consts = (self.min_alpha, self.max_alpha, self.min_transmittance)
            if torch.is_grad_enabled() and any(a.requires_grad for a in args):
                d_sum, a_sum = checkpoint(_composite, *args, *consts, use_reentrant=False)
            else:
                d_sum, a_sum = _composite(*args, *consts)
            depth_acc = depth_acc.index_copy(0, tiles, d_sum)
            alpha_acc = alpha_acc.index_copy(0, tiles, a_sum)

        def to_image(acc: Tensor) -> Tensor:
            img = acc.view(ncam, tiles_y, tiles_x, t, t).permute(0, 1, 3, 2, 4)
            return img.reshape(ncam, tiles_y * t, tiles_x * t)[:, :h, :w]

        depth_sum, alpha = to_image(depth_acc), to_image(alpha_acc)
        return depth_sum / alpha.clamp(min=1e-10), alpha

    # ------------------------------------------------------------------- loss
    def forward(
        self,
        means: Tensor,
        scales: Tensor,
        rotations: Tensor,
        opacities: Tensor,
        grid2img: Tensor,
        img_hw: Sequence[int],
        gt_depth: Tensor,
    ) -> Tensor:
        """Args:
            means: (B, P, 3) Gaussian centres, metres in the grid frame.
            scales: (B, P, 3) standard deviations in metres.
            rotations: (B, P, 4) quaternions (w, x, y, z) (normalised here).
            opacities: (B, P) in [0, 1].
            grid2img: (B, N, 4, 4) grid frame -> augmented image pixels (row 2 = camera depth, as
                for ``lidar2img`` composed with 2-D image augmentations).
            img_hw: (H, W) of the augmented image; ``gt_depth`` must have that size.
            gt_depth: (B, N, H, W) LiDAR depth in metres along the camera axis, 0 = no return.

        Returns:
            Scalar loss (float32, or float64 for float64 inputs).
        """
        if means.dim() != 3 or means.shape[-1] != 3:
            raise ValueError(f'means must have shape (B, P, 3), got {tuple(means.shape)}')
        bsz, npts = means.shape[:2]
        for name, x, tail in (
            ('scales', scales, (3,)),
            ('rotations', rotations, (4,)),
            ('opacities', opacities, ()),
        ):
            if tuple(x.shape) != (bsz, npts, *tail):
                raise ValueError(f'{name} must have shape {(bsz, npts, *tail)}, got {tuple(x.shape)}')
        if grid2img.dim() != 4 or grid2img.shape[0] != bsz or grid2img.shape[-2:] != (4, 4):
            raise ValueError(f'grid2img must have shape ({bsz}, N, 4, 4), got {tuple(grid2img.shape)}')
        height, width = int(img_hw[0]), int(img_hw[1])
        expected = (bsz, grid2img.shape[1], height, width)
        if tuple(gt_depth.shape) != expected:
            raise ValueError(
                f'gt_depth has shape {tuple(gt_depth.shape)}; for grid2img {tuple(grid2img.shape)} and '
                f'img_hw={tuple(img_hw)} it must be {expected} (pad it to the image size first)'
            )
        dtype = torch.float64 if means.dtype == torch.float64 else torch.float32
        hw = self.render_hw(img_hw)
        scale = grid2img.new_tensor([1.0 / self.pool, 1.0 / self.pool, 1.0]).to(dtype).view(1, 3, 1)
        with torch.autocast(device_type=means.device.type, enabled=False):
            target = self.target_depth(gt_depth).to(dtype)
            total = means.new_zeros((), dtype=dtype)
            num_valid = 0
            for i in range(bsz):
                proj = grid2img[i, :, :3, :].to(dtype) * scale  # (N, 3, 4) -> render pixels
                depth, alpha = self.render(
                    means[i].to(dtype),
                    scales[i].to(dtype),
                    rotations[i].to(dtype),
                    opacities[i].to(dtype),
                    proj,
                    hw,
                )
                tgt = target[i]
                valid = (
                    (alpha > self.alpha_threshold) & (tgt > self.depth_range[0]) & (tgt < self.depth_range[1])
                )
                total = total + torch.where(valid, (depth - tgt).abs(), torch.zeros_like(depth)).sum()
                num_valid += int(valid.sum())
            return self.loss_weight * total / max(1, num_valid)
