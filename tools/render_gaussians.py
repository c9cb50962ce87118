"""PNG views of a frame's latent Gaussians, for papers and debugging.

``python tools/render_gaussians.py CONFIG [CHECKPOINT] --ann-file INFOS --out DIR [--frames N]
[--data-root DIR] [--device cpu] [--pixel-size 0.1] [--cfg-options ...]``

Per frame (the first N of the info file, run in order through ``LaGSInferencer``) it writes

- ``<token>_gaussians_bev.png``: bird's-eye view of every Gaussian (all streams), a disc at its
  centre with radius its xy scale, coloured by a 3-component PCA of the splatted features (the
  paper's figure style: similar features, similar colours), drawn low to high so the top shows;
- ``<token>_occupancy_bev.png``: the splatted occupancy (eq. (1)), max over height, as a colour map.

The drawing is plain numpy + OpenCV (no plotting library), so a pixel's colour is exactly that of the
Gaussian drawn there.
"""

from __future__ import annotations

import argparse
import os
import os.path as osp
import sys

import cv2
import numpy as np

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from _cli import add_inference_model_args, check_frame_count, exit_on_user_errors, hide_gpus_for_cpu

#: Principal components shown as RGB.
PCA_COMPONENTS = 3
#: BEV pixel edge (m) when the grid gives none: 0.1 m shows the 0.4 m voxels of Occ3D as 4 pixels.
DEFAULT_PIXEL_SIZE_M = 0.1
#: Smallest disc radius (px), so that sub-pixel Gaussians stay visible.
MIN_RADIUS_PX = 1
#: Background of the BEV images (BGR): white, as in the paper's figures.
BACKGROUND_BGR = (255, 255, 255)
UINT8_MAX = 255


def pca_colours(features: np.ndarray) -> np.ndarray:
    """(G, C) features -> (G, 3) float colours in [0, 1]: the projections on the 3 leading principal
    components, ``0.5 + 0.5 * p / max|p|`` with one scale for all three (the largest projection), so
    that a weak component stays near grey instead of being stretched (constant features: 0.5).

    The component signs are fixed (largest-magnitude loading positive) so that the colours do not
    flip between runs.
    """
    feats = np.asarray(features, dtype=np.float64)
    if feats.ndim != 2 or len(feats) == 0:
        raise ValueError(f'features must be (G, C) with G > 0, got shape {feats.shape}')
    centred = feats - feats.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    comps = vt[:PCA_COMPONENTS]
    signs = np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(1)])
    proj = centred @ (comps * signs[:, None]).T
    if proj.shape[1] < PCA_COMPONENTS:  # C < 3: pad with a neutral channel
        proj = np.concatenate([proj, np.zeros((len(proj), PCA_COMPONENTS - proj.shape[1]))], 1)
    scale = np.abs(proj).max()
    return (0.5 + 0.5 * proj / (scale if scale > 0 else 1.0)).astype(np.float32)


def bev_canvas(grid_range: tuple[float, ...], pixel_size: float) -> tuple[np.ndarray, callable]:
    """A white (H, W, 3) uint8 BGR image over the grid's x / y range and the metres -> pixel map.

    Image rows go with -x (forward up), columns with -y (left to the left).
    """
    x0, y0, _, x1, y1, _ = grid_range
    rows, cols = int(round((x1 - x0) / pixel_size)), int(round((y1 - y0) / pixel_size))
    image = np.empty((rows, cols, 3), np.uint8)
    image[:] = BACKGROUND_BGR

    def to_px(xy: np.ndarray) -> np.ndarray:
        r = (x1 - xy[:, 0]) / pixel_size
        c = (y1 - xy[:, 1]) / pixel_size
        return np.stack([c, r], 1)  # OpenCV points are (column, row)

    return image, to_px


def render_gaussians_bev(
    means: np.ndarray,
    scales: np.ndarray,
    features: np.ndarray,
    grid_range: tuple[float, ...],
    pixel_size: float = DEFAULT_PIXEL_SIZE_M,
) -> np.ndarray:
    """BEV scatter of Gaussians: (G, 3) means (m), (G, 3) scales (m), (G, C) features -> (H, W, 3)
    uint8 BGR image; disc radius = mean of the x / y scales, colour = :func:`pca_colours`."""
    means, scales = np.asarray(means, np.float64), np.asarray(scales, np.float64)
    if means.shape != scales.shape or means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f'means and scales must both be (G, 3), got {means.shape} and {scales.shape}')
    colours = (pca_colours(features)[:, ::-1] * UINT8_MAX).round().astype(np.uint8)  # RGB -> BGR
    image, to_px = bev_canvas(grid_range, pixel_size)
    centres = to_px(means[:, :2]).round().astype(int)
    radii = np.maximum(MIN_RADIUS_PX, np.round(scales[:, :2].mean(1) / pixel_size)).astype(int)
    for i in np.argsort(means[:, 2], kind='stable'):  # low first: the top of the scene stays visible
        cv2.circle(
            image, tuple(int(v) for v in centres[i]), int(radii[i]), tuple(int(v) for v in colours[i]), -1
        )
    return image


def render_occupancy_bev(occupancy: np.ndarray) -> np.ndarray:
    """(X, Y, Z) splatted occupancy in [0, 1] -> (X, Y, 3) uint8 BGR: max over Z, viridis colour map,
    rows with -x and columns with -y as :func:`bev_canvas`."""
    occ = np.asarray(occupancy, dtype=np.float32)
    if occ.ndim != 3:
        raise ValueError(f'occupancy must be (X, Y, Z), got shape {occ.shape}')
    top = np.clip(occ.max(2), 0.0, 1.0)[::-1, ::-1]
    return cv2.applyColorMap((top * UINT8_MAX).round().astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def write_frame_pngs(
    gaussians: dict, grid_range: tuple[float, ...], out_dir: str, name: str, pixel_size: float
) -> list[str]:
    """Writes the two PNGs of one frame's Gaussians (the inferencer's ``gaussians`` dict); returns paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = [osp.join(out_dir, f'{name}_gaussians_bev.png')]
    cv2.imwrite(
        paths[0],
        render_gaussians_bev(
            gaussians['means'], gaussians['scales'], gaussians['features'], grid_range, pixel_size
        ),
    )
    if gaussians.get('occupancy') is not None:
        paths.append(osp.join(out_dir, f'{name}_occupancy_bev.png'))
        cv2.imwrite(paths[1], render_occupancy_bev(gaussians['occupancy']))
    return paths


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="PNG views of LaGS's latent Gaussians")
    add_inference_model_args(parser)
    parser.add_argument('--ann-file', required=True, help='mmdet3d v2 info file of the frames')
    parser.add_argument('--out', required=True, help='folder for the PNGs')
    parser.add_argument('--frames', type=int, default=1, help='render the first N frames')
    parser.add_argument(
        '--data-root', help="image paths resolve against it (default: the info file's folder)"
    )
    parser.add_argument('--pixel-size', type=float, default=DEFAULT_PIXEL_SIZE_M, help='BEV pixel edge, m')
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> list[str]:
    args = parse_args(argv)
    hide_gpus_for_cpu(args.device)
    from lags.apis import LaGSInferencer, info_file_frames

    check_frame_count(args.frames, '--frames')
    frames = info_file_frames(args.ann_file, args.data_root, args.frames)
    with exit_on_user_errors():
        inferencer = LaGSInferencer(
            args.config, args.checkpoint, device=args.device, cfg_options=args.cfg_options
        )
    grid_range = tuple(inferencer.model.grid.range)
    written = []
    for frame in frames:
        result = inferencer.step(frame, return_gaussians=True)
        if result['gaussians'] is None:
            raise SystemExit(f'{args.config}: the encoder gives no Gaussians (a dense encoder?)')
        written += write_frame_pngs(
            result['gaussians'], grid_range, args.out, str(result['token']), args.pixel_size
        )
    print('\n'.join(written))
    return written


if __name__ == '__main__':
    main()
