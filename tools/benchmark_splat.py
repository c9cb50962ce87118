"""Speed and memory of ``lags.ops.gaussian_splat``: the release's cube against the cutoff option.

Scene: the paper's two streams, 8192 fine Gaussians (scales 0.1-1.5 m) and 512 coarse ones
(1-3 m), random rotations and opacities, C feature channels, on the Occ3D grid (200 x 200 x 16,
0.4 m voxels, grid_min (-40, -40, -1)).

* release (the default, the paper configs): each Gaussian reaches every voxel of the cube of radius
  max(1, ceil(3 * largest scale / voxel)) around its centre voxel, no Mahalanobis test (the
  release's ``vsplat3d``).
* cutoff (``cutoff=3``, a speed option, not the release's numbers): only the cube voxels within
  3 sigma; each cube is cut to the ellipsoid's tight axis-aligned box, whose (x, y) columns are
  walked with the z-interval inside the ellipsoid solved in closed form.

Each variant runs on the engines of ``splat_with_footprints`` for the device: on CPU the chunked
PyTorch path (pairs as tensors, C-wide work as CSR sparse products) and the fused CPU kernel (the
default on CPU); on CUDA the chunked PyTorch path and the Triton kernels (the default on CUDA where
triton is installed). The table gives every variant against the baseline (the release cube on the
chunked PyTorch engine), so the cost of the cube (same engine, other bound) and the gain of the
engine (same bound, other engine) can be read apart; a float64 check on a small scene confirms that
the engines compute the same volumes and gradients for each variant, and that the cutoff's column
solve equals testing every cube voxel.

Every measurement runs in a fresh subprocess (peak RSS on CPU, ``max_memory_allocated`` on CUDA).
Also printed: cost against the number of Gaussians (should grow linearly) and the peak memory of
``sliding_window_attention`` (window 1024) against dense masked attention.

    python tools/benchmark_splat.py --quick          # small sizes, ~1 min on 2 CPU cores
    python tools/benchmark_splat.py                  # paper sizes (C = 256)
    python tools/benchmark_splat.py --device cuda --channels 128
    python tools/benchmark_splat.py --s2go           # S2GO size: 9000 Gaussians, 640k voxels, C = 18

``--s2go`` times only the splat (forward + backward, median of repeated runs after a warm-up that
compiles the Triton kernels) at the size the issue sets a target for: 9000 Gaussians (fine-stream
scales), the 200 x 200 x 16 grid (640k voxels) and 18 channels; target <= 1 ms on an H100.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

import torch

from lags.ops import gaussian_splat, sliding_window_attention
from lags.ops.cpu_kernels import load_splat_kernel
from lags.ops.gaussian_splat import (
    cube_footprint,
    gaussian_precision,
    pdf_weight_scale,
    splat_footprints,
    splat_with_footprints,
)
from lags.ops.triton import triton_available

GRID_MIN = (-40.0, -40.0, -1.0)
VOXEL = 0.4
GRID_SHAPE = (200, 200, 16)
CUTOFF = 3.0
FINE_SCALES = (0.1, 1.5)
COARSE_SCALES = (1.0, 3.0)
#: The S2GO size of the issue's speed target: Gaussians, channels (grid: GRID_SHAPE, 640k voxels).
S2GO_GAUSSIANS = 9000
S2GO_CHANNELS = 18
S2GO_TARGET_MS = 1.0
ENGINE_LABELS = {'torch': 'chunked PyTorch', 'cpp': 'fused CPU', 'triton': 'Triton'}


def device_engines(device):
    """The engines to measure on a device: (torch, cpp) on CPU, (torch, triton) on CUDA."""
    if device == 'cpu':
        return ('torch', 'cpp')
    return ('torch', 'triton') if triton_available() else ('torch',)


def make_scene(num_fine, num_coarse, channels, device, seed=0):
    """(1, G, .) tensors of the two streams concatenated, as the encoder splats them."""
    gen = torch.Generator().manual_seed(seed)
    extent = torch.tensor(GRID_SHAPE, dtype=torch.float32) * VOXEL
    parts = []
    for num, (lo, hi) in ((num_fine, FINE_SCALES), (num_coarse, COARSE_SCALES)):
        means = torch.tensor(GRID_MIN) + torch.rand(num, 3, generator=gen) * extent
        scales = lo + (hi - lo) * torch.rand(num, 3, generator=gen)
        parts.append((means, scales))
    total = num_fine + num_coarse
    means = torch.cat([p[0] for p in parts])[None]
    scales = torch.cat([p[1] for p in parts])[None]
    rotations = torch.randn(1, total, 4, generator=gen)
    opacities = torch.rand(1, total, generator=gen)
    features = torch.randn(1, total, channels, generator=gen)
    return [t.to(device).requires_grad_() for t in (means, scales, rotations, opacities, features)]


#: The variants measured: kind -> cutoff passed to gaussian_splat.
KINDS = {'release': None, 'cutoff': CUTOFF}
KIND_LABELS = {'release': 'release cube', 'cutoff': 'cutoff 3 (option)'}


def splat_kind(kind):
    """gaussian_splat with the variant's cutoff (same arguments otherwise)."""

    def fn(means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, backend=None):
        return gaussian_splat(
            means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, KINDS[kind],
            backend=backend,
        )  # fmt: skip

    return fn


def cube_scan_with_cutoff(
    means, scales, rotations, opacities, features, grid_min, voxel_size, grid_shape, backend=None
):
    """The cutoff variant computed by testing every voxel of each release cube (``box_scan=True``)."""
    precision, _ = gaussian_precision(scales, rotations)
    gmin = torch.tensor(grid_min, dtype=means.dtype, device=means.device)
    vsize = torch.tensor(voxel_size, dtype=means.dtype, device=means.device)
    with torch.no_grad():
        lo, size = cube_footprint(means, scales, gmin, vsize, grid_shape)[:2]
    return splat_with_footprints(
        means, precision, pdf_weight_scale(opacities, scales), features, lo, size, gmin, vsize, grid_shape,
        CUTOFF, box_scan=True, backend=backend,
    )  # fmt: skip


def box_voxels(inputs, kind):
    """Voxels in all footprint boxes: the release visits each; the cutoff variant solves columns."""
    means, scales, rotations, opacities = (t.detach() for t in inputs[:4])
    gmin = torch.tensor(GRID_MIN)
    vsize = torch.full((3,), VOXEL)
    cov_diag = gaussian_precision(scales, rotations)[1]
    _, size = splat_footprints(means, scales, cov_diag, opacities, gmin, vsize, GRID_SHAPE, KINDS[kind])[:2]
    return int(size.prod(-1).sum())


def agreement(device, fine=96, coarse=8, channels=5):
    """Max relative difference, in float64, between computations of the same function on a small scene:
    every engine per variant, and the cutoff variant's column solve against a scan of the cubes.

    float64 because in float32 the result near the cutoff surface depends on rounding (a pair with
    q within ~1e-5 of cutoff**2 may fall on either side), so float32 variants differ by design.
    """
    inputs = [t.detach().double() for t in make_scene(fine, coarse, channels, device, seed=1)]
    engines = device_engines(device)
    groups = {
        'release': [(splat_kind('release'), e) for e in engines],
        'cutoff': [(splat_kind('cutoff'), e) for e in engines]
        + [(cube_scan_with_cutoff, e) for e in engines],
    }
    worst = 0.0
    for members in groups.values():
        outputs = []
        for fn, engine in members:
            leaves = [t.clone().requires_grad_() for t in inputs]
            occ, feat = fn(*leaves, GRID_MIN, (VOXEL,) * 3, GRID_SHAPE, backend=engine)
            weights = torch.linspace(-1.0, 1.0, channels, dtype=feat.dtype, device=device).view(
                1, -1, 1, 1, 1
            )
            (occ.sum() + (feat * weights).sum()).backward()
            outputs.append([occ.detach(), feat.detach()] + [t.grad for t in leaves])
        worst = max(
            [worst]
            + [
                float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))
                for other in outputs[1:]
                for a, b in zip(other, outputs[0])
            ]
        )
    return worst


# ------------------------------------------------------------------ worker side
def _sync(device):
    if device.startswith('cuda'):
        torch.cuda.synchronize()


def _rss_kib(field):
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def worker(args):
    device = args.device
    torch.manual_seed(0)
    out = {}
    if args.worker in KINDS:
        if device == 'cpu' and args.backend != 'torch':
            load_splat_kernel(required=True)  # build / load the fused kernel before the clock starts
        inputs = make_scene(args.fine, args.coarse, args.channels, device)
        fn = splat_kind(args.worker)

        def splat():
            return fn(*inputs, GRID_MIN, (VOXEL,) * 3, GRID_SHAPE, backend=args.backend)

        if device.startswith('cuda'):  # compile the Triton kernels / warm the allocator off the clock
            occ, feat = splat()
            (occ.sum() + feat.sum()).backward()
            _sync(device)

    else:  # window attention: 'wsa' or 'dense'
        gen = torch.Generator().manual_seed(0)
        shape = (1, args.heads, args.length, args.head_dim)
        q, k, v = (torch.randn(shape, generator=gen).to(device).requires_grad_() for _ in range(3))
    if device.startswith('cuda'):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = _rss_kib('VmRSS:')
    t0 = time.perf_counter()
    if args.worker in KINDS:
        forward, backward = [], []
        for _ in range(max(1, args.repeats)):  # the median of the repeats is reported
            t0 = time.perf_counter()
            occ, feat = splat()
            _sync(device)
            t1 = time.perf_counter()
            (occ.sum() + feat.sum()).backward()
            _sync(device)
            forward.append(t1 - t0)
            backward.append(time.perf_counter() - t1)
        out.update(
            forward_s=sorted(forward)[len(forward) // 2],
            backward_s=sorted(backward)[len(backward) // 2],
            occupied=float((occ > 0).float().mean()),
        )
    else:
        if args.worker == 'wsa':
            o = sliding_window_attention(q, k, v, args.window)
        else:
            pos = torch.arange(args.length, device=device)
            mask = (pos[:, None] - pos[None]).abs() <= args.window // 2
            o = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        o.sum().backward()
        _sync(device)
        out.update(time_s=time.perf_counter() - t0)
    if device.startswith('cuda'):
        out['peak_mib'] = (torch.cuda.max_memory_allocated() - base) / 2**20
    else:
        out['peak_mib'] = (_rss_kib('VmHWM:') - base) / 1024
    print('RESULT ' + json.dumps(out))


# ------------------------------------------------------------------ driver side
def s2go(args):
    """The splat alone at the S2GO size, every engine of the device, in fresh processes."""
    args.channels = S2GO_CHANNELS
    print(
        f'S2GO size on {args.device}: {S2GO_GAUSSIANS} Gaussians (scales {FINE_SCALES} m), grid {GRID_SHAPE} '
        f'({math.prod(GRID_SHAPE)} voxels), C = {S2GO_CHANNELS}, median of {args.repeats} runs'
    )
    print(f'{"engine":<18}{"forward ms":>12}{"backward ms":>13}{"total ms":>10}{"peak MiB":>10}')
    for engine in device_engines(args.device):
        r = run_worker(
            args, worker='release', backend=engine, fine=S2GO_GAUSSIANS, coarse=0, repeats=args.repeats
        )
        if 'error' in r:
            print(f'{ENGINE_LABELS[engine]:<18} failed: {r["error"]}')
            continue
        fwd, bwd = 1e3 * r['forward_s'], 1e3 * r['backward_s']
        print(f'{ENGINE_LABELS[engine]:<18}{fwd:>12.3f}{bwd:>13.3f}{fwd + bwd:>10.3f}{r["peak_mib"]:>10.0f}')
    print(f'target: <= {S2GO_TARGET_MS:g} ms forward + backward on an H100 (Triton engine)')


def linear_fit(points):
    """Least-squares ``t = fixed + slope * n`` over (n, t) points; also the largest relative residual."""
    n = torch.tensor([p[0] for p in points], dtype=torch.float64)
    t = torch.tensor([p[1] for p in points], dtype=torch.float64)
    design = torch.stack((torch.ones_like(n), n), 1)
    fixed, slope = torch.linalg.lstsq(design, t.unsqueeze(1)).solution.squeeze(1).tolist()
    worst = float(((fixed + slope * n - t).abs() / t).max())
    return fixed, slope, worst


def run_worker(args, **kw):
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        '--device',
        args.device,
        '--channels',
        str(args.channels),
    ]
    if args.threads:
        cmd += ['--threads', str(args.threads)]
    for key, value in kw.items():
        cmd += [f'--{key.replace("_", "-")}', str(value)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith('RESULT '):
            return json.loads(line[7:])
    tail = (proc.stdout + proc.stderr)[-600:].strip().splitlines()
    return {'error': tail[-1] if tail else f'exit {proc.returncode}'}


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    parser.add_argument('--channels', type=int, default=256, help='feature channels C (paper: 256)')
    parser.add_argument('--quick', action='store_true', help='smaller sizes: 2048 + 128 Gaussians, C = 32')
    parser.add_argument('--threads', type=int, default=0, help='torch intra-op threads (0: torch default)')
    parser.add_argument('--skip-scaling', action='store_true')
    parser.add_argument('--skip-wsa', action='store_true')
    parser.add_argument(
        '--s2go', action='store_true',
        help=f'only the splat, S2GO size ({S2GO_GAUSSIANS} Gaussians, 640k voxels, C = {S2GO_CHANNELS})',
    )  # fmt: skip
    parser.add_argument(
        '--repeats', type=int, default=0, help='timed runs per measurement (0: 20 on CUDA, 1 on CPU)'
    )
    # worker-only arguments
    parser.add_argument('--worker', help=argparse.SUPPRESS)
    parser.add_argument('--fine', type=int, default=8192, help=argparse.SUPPRESS)
    parser.add_argument('--coarse', type=int, default=512, help=argparse.SUPPRESS)
    parser.add_argument('--length', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--heads', type=int, default=8, help=argparse.SUPPRESS)
    parser.add_argument('--head-dim', type=int, default=32, help=argparse.SUPPRESS)
    parser.add_argument('--window', type=int, default=1024, help=argparse.SUPPRESS)
    parser.add_argument('--backend', default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.repeats:
        args.repeats = 20 if args.device.startswith('cuda') else 1
    if args.worker:
        worker(args)
        return
    if args.s2go:
        s2go(args)
        return
    if args.quick:
        args.channels = min(args.channels, 32)
    fine, coarse = (2048, 128) if args.quick else (8192, 512)
    print(f'device {args.device}, threads {torch.get_num_threads()}, C = {args.channels}, grid {GRID_SHAPE}')

    # 1. the release cube vs the cutoff option, same scene; every variant in its own process.
    scene = make_scene(fine, coarse, 1, 'cpu')
    pairs = {kind: box_voxels(scene, kind) for kind in KINDS}
    engines = device_engines(args.device)
    variants = [(kind, engine) for kind in KINDS for engine in engines]
    res = {v: run_worker(args, worker=v[0], backend=v[1], fine=fine, coarse=coarse) for v in variants}
    print(f'\n{fine} fine + {coarse} coarse Gaussians, forward + backward')
    print(
        f'{"bound":<20}{"engine":<16}{"box voxels (M)":>15}{"forward s":>11}{"backward s":>12}'
        f'{"total s":>9}{"vs baseline":>13}{"peak MiB":>10}'
    )
    baseline = res[('release', 'torch')]
    t_base = baseline.get('forward_s', math.nan) + baseline.get('backward_s', math.nan)
    for kind, engine in variants:
        r = res[(kind, engine)]
        name, label = KIND_LABELS[kind], ENGINE_LABELS[engine]
        if 'error' in r:
            print(f'{name:<20}{label:<16} failed: {r["error"]}')
            continue
        total = r['forward_s'] + r['backward_s']
        print(
            f'{name:<20}{label:<16}{pairs[kind] / 1e6:>15.2f}{r["forward_s"]:>11.2f}{r["backward_s"]:>12.2f}'
            f'{total:>9.2f}{t_base / total:>12.2f}x{r["peak_mib"]:>10.0f}'
        )
    default = ('release', engines[-1])  # what backend='auto' runs on the device (paper configs)
    if 'error' not in res[default] and math.isfinite(t_base):
        t_default = res[default]['forward_s'] + res[default]['backward_s']
        print(
            f'speed-up of gaussian_splat (default engine, release cube) over the chunked PyTorch engine: '
            f'{t_base / t_default:.2f}x; occupied fraction {res[default]["occupied"]:.3f}'
        )
    fast = engines[-1]
    if all('error' not in res[(k, fast)] for k in KINDS):
        t_r = res[('release', fast)]['forward_s'] + res[('release', fast)]['backward_s']
        t_c = res[('cutoff', fast)]['forward_s'] + res[('cutoff', fast)]['backward_s']
        print(
            f'same {ENGINE_LABELS[fast]} engine, release cube / cutoff 3: {t_r / t_c:.2f}x time, '
            f"{pairs['release'] / pairs['cutoff']:.2f}x box voxels (the cost of the release's cube)"
        )
    print(f'float64 agreement of the engines (occ, feat, all five gradients): {agreement(args.device):.1e}')

    # 2. cost against the number of Gaussians (fine-stream scales), the release cube.
    if not args.skip_scaling:
        counts = (512, 1024, 2048, 4096) if args.quick else (2048, 4096, 8192, 16384, 32768)
        print(f'\ncost against the number of Gaussians (scales {FINE_SCALES} m), release cube')
        print(
            f'{"Gaussians":>10}{"box voxels (M)":>16}{"fwd+bwd s":>11}{"us / Gaussian":>15}{"peak MiB":>10}'
        )
        measured = []
        for num in counts:
            r = run_worker(args, worker='release', fine=num, coarse=0)
            p = box_voxels(make_scene(num, 0, 1, 'cpu'), 'release')
            if 'error' in r:
                print(f'{num:>10} failed: {r["error"]}')
                continue
            total = r['forward_s'] + r['backward_s']
            measured.append((num, total))
            print(f'{num:>10}{p / 1e6:>16.2f}{total:>11.2f}{1e6 * total / num:>15.1f}{r["peak_mib"]:>10.0f}')
        if len(measured) >= 3:
            fixed, per_gaussian, worst = linear_fit(measured)
            print(
                f'least-squares fit: {fixed:.2f} s (the volume passes, independent of the Gaussians) + '
                f'{1e6 * per_gaussian:.1f} us per Gaussian; largest deviation from it {100 * worst:.0f}%'
            )

    # 3. window attention memory.
    if not args.skip_wsa:
        lengths = (2048, 4096, 8192) if args.quick else (8192, 16384, 32768)
        heads = 2 if args.quick else 8
        window = 256 if args.quick else 1024
        print(f'\nwindow attention, H = {heads}, D = 32, window {window}, forward + backward')
        print(f'{"L":>7}{"WSA MiB":>10}{"WSA s":>8}{"dense MiB":>11}{"dense s":>9}')
        for length in lengths:
            r = run_worker(args, worker='wsa', length=length, heads=heads, window=window)
            dense_gib = 3 * heads * length**2 * 4 / 2**30  # scores, probabilities, their gradient
            if dense_gib < 4:
                d = run_worker(args, worker='dense', length=length, heads=heads, window=window)
                dense = (
                    f'{d["peak_mib"]:>11.0f}{d["time_s"]:>9.2f}'
                    if 'error' not in d
                    else f'  failed: {d["error"]}'
                )
            else:
                dense = f'{"~" + str(math.ceil(dense_gib * 1024)):>11}{"skipped":>9}'
            wsa = (
                f'{r["peak_mib"]:>10.0f}{r["time_s"]:>8.2f}' if 'error' not in r else f' failed: {r["error"]}'
            )
            print(f'{length:>7}{wsa}{dense}')


if __name__ == '__main__':
    main()
