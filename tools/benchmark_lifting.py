"""Benchmark of LSS lifting + voxel pooling: lags' planned, chunked pooling vs a per-camera loop.

Paper configuration by default: 6 cameras, 92 depth bins over [1, 45] m, a 20x50 feature map
(320x800 images at stride 16), 64 context channels, the 200x200x16 grid of 0.4 m voxels. The
calibration is the real nuScenes keyframe of the optional fixture folder (``DEMO_DIR``) when it exists (else a
synthetic ring of six nuScenes-like cameras), with the 320x800 training augmentation (resize 0.5,
crop 130 rows).

Variants, all measured in the same run on the same inputs:

* ``baseline``: a straightforward per-camera loop; for every (sample, camera) it computes the
  camera's frustum geometry, materialises that camera's ``(D, h, w, C)`` outer product, masks
  the points inside the grid and scatter-adds them (``index_add_``) into the volume, with plain
  autograd.
* ``lags (plan + pool)``: ``LSSViewTransformer.build_plan`` (geometry and pooling indices for the
  whole batch at once) followed by ``lss_voxel_pool`` (chunked, own backward), i.e. one forward.
* ``lags (pool, cached plan)``: pooling only, the plan reused (unchanged cameras).

Times come from one process, the variants interleaved round by round (one warm-up round), so
that a change of machine load hits all of them alike; the ratio uses the minimum over rounds.
Peak memory is measured separately, one subprocess per variant, so that each peak is its own
(CUDA: ``max_memory_allocated`` above the inputs; CPU: growth of the peak resident set over the
inputs and the plan).

Usage::

    python tools/benchmark_lifting.py [--channels 64] [--device cpu|cuda] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import os.path as osp
import pickle
import resource
import statistics
import subprocess
import sys
import time

import torch

REPO_ROOT = osp.dirname(osp.dirname(osp.abspath(__file__)))
DEMO_DIR = osp.join(osp.dirname(REPO_ROOT), 'shared', 'data', 'nuscenes-demo')
VARIANTS = ('baseline', 'lags (plan + pool)', 'lags (pool, cached plan)')


def _calibration(num_cams: int) -> tuple[torch.Tensor, torch.Tensor, str]:
    """cam2img (N, 3, 3) and lidar2cam (N, 4, 4) float64, and where they came from."""
    pkl = osp.join(DEMO_DIR, 'n015-2018-07-24-11-22-45+0800.pkl')
    if num_cams == 6 and osp.exists(pkl):
        from lags.datasets.transforms import NUSCENES_CAMERA_NAMES  # workers only (imports mmdet3d)

        with open(pkl, 'rb') as f:
            info = pickle.load(f)['data_list'][0]
        cams = [info['images'][c] for c in NUSCENES_CAMERA_NAMES]
        cam2img = torch.tensor([c['cam2img'] for c in cams], dtype=torch.float64)[:, :3, :3]
        lidar2cam = torch.tensor([c['lidar2cam'] for c in cams], dtype=torch.float64)
        return cam2img, lidar2cam, 'nuScenes demo keyframe'
    cam2img = torch.tensor([[1260.0, 0, 800], [0, 1260, 450], [0, 0, 1]], dtype=torch.float64)
    mats = []
    for n in range(num_cams):
        yaw = 2 * torch.pi * n / num_cams
        c, s = float(torch.cos(torch.tensor(yaw))), float(torch.sin(torch.tensor(yaw)))
        cam2lidar = torch.eye(4, dtype=torch.float64)
        # camera x right, y down, z forward; LiDAR z up
        cam2lidar[:3, :3] = torch.tensor([[s, 0, c], [-c, 0, s], [0, -1, 0]], dtype=torch.float64)
        cam2lidar[2, 3] = 1.5
        mats.append(torch.linalg.inv(cam2lidar))
    return cam2img.expand(num_cams, 3, 3).clone(), torch.stack(mats), 'synthetic camera ring'


def _inputs(args, device: torch.device) -> dict:
    gen = torch.Generator().manual_seed(0)
    cam2img, lidar2cam, source = _calibration(args.cams)
    aug = torch.eye(4, dtype=torch.float64)
    aug[0, 0] = aug[1, 1] = 0.5
    aug[1, 2] = -130.0  # crop 130 rows (the pipeline's depth-scaled img_aug_mat: column 2)
    b, n, d, (h, w) = args.batch, args.cams, args.bins, args.feat
    logits = torch.randn(b, n, d, h, w, generator=gen)
    return dict(
        depth=torch.softmax(logits, dim=2).to(device),
        context=torch.randn(b, n, args.channels, h, w, generator=gen).to(device),
        cam2img=cam2img.expand(b, n, 3, 3).to(device),
        lidar2cam=lidar2cam.expand(b, n, 4, 4).to(device),
        img_aug_matrix=aug.expand(b, n, 4, 4).to(device),
        source=source,
    )


def baseline_lift(depth, context, cam2img, lidar2cam, img_aug_matrix, bin_depths, vt) -> torch.Tensor:
    """The straightforward way: loop over cameras, outer product per camera, scatter-add (float64
    geometry; the release's corner rays, bin starts and truncation)."""
    bsz, ncam, nbin, h, w = depth.shape
    chans = context.shape[2]
    nx, ny, nz = vt.grid.shape
    gmin = torch.tensor(vt.grid.min, dtype=torch.float64, device=depth.device)
    vsize = torch.tensor(vt.grid.voxel_size, dtype=torch.float64, device=depth.device)
    shape = torch.tensor(vt.grid.shape, device=depth.device)
    out = context.new_zeros(bsz, nx * ny * nz, chans)
    ds = vt.downsample
    dev = depth.device
    us = (torch.arange(w, device=dev) * ds).double()
    vs = (torch.arange(h, device=dev) * ds).double()
    dc = bin_depths.to(dev).double()
    frustum = torch.stack(
        [
            us.view(1, 1, w).expand(nbin, h, w),
            vs.view(1, h, 1).expand(nbin, h, w),
            dc.view(nbin, 1, 1).expand(nbin, h, w),
            torch.ones(nbin, h, w, dtype=torch.float64, device=dev),
        ],
        dim=-1,
    )  # (D, h, w, 4)
    for b in range(bsz):
        for n in range(ncam):
            pix = torch.cat([frustum[..., :2] * frustum[..., 2:3], frustum[..., 2:3]], dim=-1)
            k_aug = img_aug_matrix[b, n, :3, :3].double() @ cam2img[b, n].double()
            cam = pix @ torch.linalg.inv(k_aug).T
            cam = torch.cat([cam, torch.ones_like(cam[..., :1])], dim=-1)
            pts = (cam @ torch.linalg.inv(lidar2cam[b, n].double()).T)[..., :3]
            idx = ((pts - gmin) / vsize).long().reshape(-1, 3)  # truncation toward zero
            keep = ((idx >= 0) & (idx < shape)).all(dim=1)
            flat = (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]
            feat = depth[b, n].unsqueeze(-1) * context[b, n].permute(1, 2, 0).unsqueeze(0)
            out[b].index_add_(0, flat[keep], feat.reshape(-1, chans)[keep])
    return out.view(bsz, nx, ny, nz, chans).permute(0, 4, 1, 2, 3)


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


class Bench:
    """Inputs, a cached plan and one callable per variant (forward, optionally + backward)."""

    def __init__(self, args) -> None:
        import lags  # noqa: F401  (registration)
        from lags.models.view_transformers import LSSViewTransformer, lss_voxel_pool

        self.device = torch.device(args.device)
        self.inp = _inputs(args, self.device)
        # The lifting alone is timed (depth and context are inputs): a tiny released depth head.
        head = dict(
            type='CameraAwareDepthNet',
            mid_channels=8,
            context_channels=args.channels,
            num_blocks=0,
            with_aspp=False,
        )
        # The paper's Occ3D-nuScenes grid (200 x 200 x 16 voxels of 0.4 m).
        grid = dict(range=(-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), voxel_size=(0.4, 0.4, 0.4))
        self.vt = LSSViewTransformer(
            grid=grid, in_channels=8, depth_head=head, with_loss=False, num_bins=args.bins
        )
        self.vt.to(self.device)
        self.geo = {k: self.inp[k] for k in ('cam2img', 'lidar2cam', 'img_aug_matrix')}
        self.feat = args.feat
        self.pool = lss_voxel_pool
        self.cached = self.vt.build_plan(self.feat, **self.geo)

    def run(self, variant: str, backward: bool) -> torch.Tensor:
        depth = self.inp['depth'].detach().requires_grad_(backward)
        context = self.inp['context'].detach().requires_grad_(backward)
        if variant == 'baseline':
            out = baseline_lift(depth, context, bin_depths=self.vt.bin_depths, vt=self.vt, **self.geo)
        elif variant == 'lags (plan + pool)':
            out = self.pool(depth, context, self.vt.build_plan(self.feat, **self.geo))
        else:
            out = self.pool(depth, context, self.cached)
        if backward:
            (out * 1e-3).sum().backward()
        if self.device.type == 'cuda':
            torch.cuda.synchronize()
        return out.detach()


def peak_worker(args) -> dict:
    """Peak memory (MiB) of one forward + backward of ``args.variant``, above inputs and plan."""
    bench = Bench(args)
    if bench.device.type == 'cuda':
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        out = bench.run(args.variant, backward=True)
        peak = (torch.cuda.max_memory_allocated() - base) / 2**20
    else:
        base = _peak_rss_mib()
        out = bench.run(args.variant, backward=True)
        peak = _peak_rss_mib() - base
    return dict(peak_mib=peak, checksum=float(out.double().sum()))


def time_all(args) -> dict:
    """Times of every variant, interleaved round by round so that load changes hit all alike."""
    bench = Bench(args)
    times = {(v, bwd): [] for v in VARIANTS for bwd in (False, True)}
    for rnd in range(args.repeats + 1):
        for key in times:
            start = time.perf_counter()
            bench.run(*key)
            if rnd > 0:  # round 0 is the warm-up
                times[key].append(1e3 * (time.perf_counter() - start))
    return {key: (min(t), statistics.median(t)) for key, t in times.items()}, bench.inp['source']


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        '--channels', type=int, default=64, help='context channels C (>= 64 for the paper check)'
    )
    parser.add_argument('--cams', type=int, default=6)
    parser.add_argument('--bins', type=int, default=92)
    parser.add_argument('--feat', type=int, nargs=2, default=(20, 50), metavar=('H', 'W'))
    parser.add_argument('--batch', type=int, default=1)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    parser.add_argument('--variant', choices=VARIANTS, help=argparse.SUPPRESS)  # peak-memory worker
    args = parser.parse_args()
    args.feat = tuple(args.feat)
    if args.variant:
        print(json.dumps(peak_worker(args)))
        return

    peaks = {}
    for variant in VARIANTS:
        cmd = [sys.executable, osp.abspath(__file__), '--variant', variant]
        for key in ('channels', 'cams', 'bins', 'batch', 'device'):
            cmd += [f'--{key}', str(getattr(args, key))]
        cmd += ['--feat', *map(str, args.feat)]
        env = dict(os.environ)
        paths = (osp.join(REPO_ROOT, 'projects', 'LaGS'), env.get('PYTHONPATH'))
        env['PYTHONPATH'] = os.pathsep.join(p for p in paths if p)
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            sys.exit(f'{variant} failed:\n{proc.stderr[-4000:]}')
        peaks[variant] = json.loads(proc.stdout.strip().splitlines()[-1])
    times, source = time_all(args)

    b, n, d, (h, w), c = args.batch, args.cams, args.bins, args.feat, args.channels
    print(
        f'LSS lifting + pooling: B={b}, {n} cameras, {d} bins, {h}x{w} features, C={c}, grid 200x200x16, '
        f'device={args.device} ({torch.get_num_threads()} threads), calibration: {source}, '
        f'{args.repeats} interleaved rounds (min / median ms)'
    )
    print(f'{"variant":<26} {"fwd ms":>16} {"fwd+bwd ms":>16} {"peak MiB":>10} {"checksum":>12}')
    for v in VARIANTS:
        (f_min, f_med), (fb_min, fb_med) = times[(v, False)], times[(v, True)]
        print(
            f'{v:<26} {f_min:>7.1f} / {f_med:>6.1f} {fb_min:>7.1f} / {fb_med:>6.1f} '
            f'{peaks[v]["peak_mib"]:>10.1f} {peaks[v]["checksum"]:>12.4f}'
        )
    for v in VARIANTS[1:]:
        fwd = times[('baseline', False)][0] / times[(v, False)][0]
        fwd_bwd = times[('baseline', True)][0] / times[(v, True)][0]
        mem = peaks['baseline']['peak_mib'] / max(peaks[v]['peak_mib'], 1e-6)
        print(
            f'baseline / {v}: time fwd {fwd:.2f}x, fwd+bwd {fwd_bwd:.2f}x (min over rounds); '
            f'peak memory {mem:.2f}x'
        )
    ref = peaks['baseline']['checksum']
    rel = max(abs(peaks[v]['checksum'] - ref) for v in VARIANTS) / max(abs(ref), 1e-12)
    print(f'outputs agree: largest relative checksum difference {rel:.2e}')


if __name__ == '__main__':
    main()
