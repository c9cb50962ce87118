"""Per-stage latency and peak memory of a LaGS config, like the paper's runtime table.

    python tools/benchmark.py CONFIG [--device cuda] [--dtype bf16] [--iters 5] [--backward]

Inputs are random images and the config's camera geometry is replaced by a ring of cameras around
the ego car (the stages' cost does not depend on the image content), so no dataset is needed.
Stages are timed with forward hooks on the detector's sub-modules; the splat is timed inside the
encoder. The first ``--warmup`` iterations are not counted.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict
from contextlib import nullcontext

import numpy as np
import torch
from mmengine.config import Config, DictAction

STAGES = ('img_backbone', 'img_neck', 'view_transformer', 'voxel_backbone', 'encoder', 'decoder')


def ring_cameras(num_cams: int, height: int, width: int) -> dict[str, np.ndarray]:
    """cam2img / lidar2cam / img_aug_mat / lidar2img (N, 4, 4) of cameras evenly spaced in yaw."""
    cam2img, lidar2cam = [], []
    focal = width / (2 * math.tan(math.radians(35)))
    for i in range(num_cams):
        yaw = 2 * math.pi * i / num_cams
        c, s = math.cos(yaw), math.sin(yaw)
        extr = np.eye(4)
        extr[:3, :3] = [[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]]
        extr[:3, 3] = [0.0, 1.6, 0.0]  # camera 1.6 m above the LiDAR origin
        intr = np.eye(4)
        intr[:3, :3] = [[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]
        cam2img.append(intr)
        lidar2cam.append(extr)
    cam2img, lidar2cam = np.stack(cam2img), np.stack(lidar2cam)
    return dict(
        cam2img=cam2img,
        lidar2cam=lidar2cam,
        img_aug_mat=np.tile(np.eye(4), (num_cams, 1, 1)),
        lidar2img=cam2img @ lidar2cam,
        lidar2ego=np.eye(4),
        ego2global=np.eye(4),
    )


class StageTimer:
    """Wall time of each hooked module's forward (synchronising CUDA), summed per iteration."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.starts: dict[str, float] = {}
        self.totals: dict[str, list[float]] = defaultdict(list)
        self.current: dict[str, float] = defaultdict(float)

    def _sync(self) -> None:
        if self.device.type == 'cuda':
            torch.cuda.synchronize(self.device)

    def hook(self, module: torch.nn.Module, name: str) -> None:
        def pre(*_):
            self._sync()
            self.starts[name] = time.perf_counter()

        def post(*_):
            self._sync()
            self.current[name] += time.perf_counter() - self.starts.pop(name)

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    def end_iteration(self) -> None:
        for name, value in self.current.items():
            self.totals[name].append(value)
        self.current = defaultdict(float)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('config')
    parser.add_argument('--device', default='cuda' if torch.cuda.is_available() else 'cpu')
    parser.add_argument('--dtype', choices=('fp32', 'bf16'), default='fp32')
    parser.add_argument('--iters', type=int, default=3)
    parser.add_argument('--warmup', type=int, default=1)
    parser.add_argument('--batch', type=int, default=1)
    parser.add_argument('--num-cams', type=int, default=6)
    parser.add_argument('--image-size', type=int, nargs=2, default=None, metavar=('H', 'W'))
    parser.add_argument('--backward', action='store_true', help='time a training step (loss + backward)')
    parser.add_argument('--cfg-options', nargs='+', action=DictAction)
    args = parser.parse_args()

    from mmdet3d.registry import MODELS
    from mmdet3d.structures import Det3DDataSample, LiDARInstance3DBoxes
    from mmengine.registry import init_default_scope
    from mmengine.structures import InstanceData

    import lags  # noqa: F401  (registration)
    from lags.apis.config_checks import merge_cfg_options
    from lags.datasets.transforms import LaGSGridFrame

    cfg = merge_cfg_options(Config.fromfile(args.config), args.cfg_options, args.config)
    init_default_scope(cfg.get('default_scope', 'mmdet3d'))
    device = torch.device(args.device)
    model = MODELS.build(cfg.model).to(device)
    model.train(args.backward)
    height, width = args.image_size or cfg.get('image_size', (320, 800))
    grid = model.grid.shape
    # The grid-frame matrices the model reads, written as the pipeline writes them.
    geometry = LaGSGridFrame(model.grid.frame).transform(ring_cameras(args.num_cams, height, width))

    def make_batch() -> dict:
        samples = []
        for _ in range(args.batch):
            sample = Det3DDataSample(metainfo=dict(geometry))
            sample.gt_pano_sem = torch.randint(0, 18, grid)
            sample.gt_pano_inst = torch.where(sample.gt_pano_sem == 4, 1, 0)
            sample.mask_camera = torch.ones(grid, dtype=torch.bool)
            sample.gt_depth = torch.rand(args.num_cams, height, width) * 40
            gt = InstanceData()
            gt.bboxes_3d = LiDARInstance3DBoxes(
                torch.tensor([[5.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0]]), 9
            )
            gt.labels_3d = torch.tensor([4])
            gt.instance_ids = torch.tensor([1])
            sample.gt_instances_3d = gt
            samples.append(sample)
        imgs = [torch.randint(0, 255, (args.num_cams, 3, height, width), dtype=torch.uint8) for _ in samples]
        return model.data_preprocessor(
            dict(inputs=dict(img=imgs), data_samples=samples), training=args.backward
        )

    timer = StageTimer(device)
    for name in STAGES:
        timer.hook(getattr(model, name), name)
    timer.hook(model.encoder.splatter, 'encoder.splatter') if hasattr(model.encoder, 'splatter') else None
    autocast = (
        torch.autocast(device_type=device.type, dtype=torch.bfloat16)
        if args.dtype == 'bf16'
        else nullcontext()
    )
    totals = []
    if device.type == 'cuda':
        torch.cuda.reset_peak_memory_stats(device)
    for it in range(args.warmup + args.iters):
        data = make_batch()
        start = time.perf_counter()
        with autocast:
            if args.backward:
                losses = model(data['inputs'], data['data_samples'], mode='loss')
                loss = sum(v for k, v in losses.items() if 'loss' in k)
                loss.backward()
                model.zero_grad(set_to_none=True)
            else:
                with torch.no_grad():
                    model(data['inputs'], data['data_samples'], mode='predict')
        if device.type == 'cuda':
            torch.cuda.synchronize(device)
        elapsed = time.perf_counter() - start
        timer.end_iteration()
        if it >= args.warmup:
            totals.append(elapsed)
        else:
            timer.totals.clear()
    mode = 'train step (forward + loss + backward)' if args.backward else 'inference (predict)'
    card = torch.cuda.get_device_name(device) if device.type == 'cuda' else 'CPU'
    print(f'config: {args.config}')
    print(f'device: {device} ({card}), dtype {args.dtype}, batch {args.batch}, {args.num_cams} cameras')
    print(f'images {height}x{width}, grid {grid}; {mode}')
    print(f'{"stage":<20} {"ms":>10}')
    for name in (*STAGES, 'encoder.splatter'):
        if timer.totals.get(name):
            print(f'{name:<20} {1000 * float(np.mean(timer.totals[name])):10.1f}')
    print(f'{"total":<20} {1000 * float(np.mean(totals)):10.1f}')
    if device.type == 'cuda':
        print(f'peak memory: {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB')
    else:
        import resource

        peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f'peak resident memory (process): {peak_gib:.2f} GiB')


if __name__ == '__main__':
    main()
