"""Render predicted panoptic voxels over time, one PNG per scene, colours consistent per track id.

    python tools/render_predictions.py --ann-file INFOS --data-root ROOT --out DIR \
        --pred LaGS=work_dirs/demo/pred_lags --pred Per-Frame=work_dirs/demo/pred_perframe

Each PNG has a row of bird's-eye views for the ground truth and one per prediction folder (the
offline format of ``tools/eval_predictions.py``: ``<dir>/<scene_token>/<token>.npz``), one column
per frame. Stuff keeps its class colour; thing voxels take the colour of their id.
"""

from __future__ import annotations

import argparse
import os
import os.path as osp
import sys

import cv2
import numpy as np
from mmengine.fileio import load

from lags.datasets.visualization import render_panoptic_sequence
from lags.evaluation.functional.prediction_io import load_prediction, prediction_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--ann-file', required=True, help='info pkl of the scenes to render')
    parser.add_argument('--data-root', required=True, help='folder the infos occ_path values are relative to')
    parser.add_argument('--pred', action='append', default=[], metavar='NAME=DIR', help='a prediction folder')
    parser.add_argument('--out', required=True, help='output folder for the PNGs')
    parser.add_argument('--max-frames', type=int, default=8)
    parser.add_argument('--scale', type=int, default=4, help='pixels per voxel')
    args = parser.parse_args(argv)

    infos = load(args.ann_file)
    meta, data_list = infos['metainfo'], infos['data_list']
    palette, free_label = meta['palette'], int(meta.get('free_label', len(meta['classes']) - 1))
    preds = []
    for item in args.pred:
        if '=' not in item:
            parser.error(f'--pred expects NAME=DIR, got {item!r}')
        name, folder = item.split('=', 1)
        preds.append((name, folder))
    scenes: dict[str, list[dict]] = {}
    for info in data_list:
        scenes.setdefault(info['scene_token'], []).append(info)
    os.makedirs(args.out, exist_ok=True)
    for scene_token, frames in scenes.items():
        frames = sorted(frames, key=lambda i: i['frame_idx'])[: args.max_frames]
        gt, masks = [], []
        for info in frames:
            labels = np.load(osp.join(args.data_root, info['occ_path']))
            visible = labels['mask_camera'].astype(bool)  # only the scored region is drawn
            masks.append(visible)
            gt.append(
                (
                    np.where(visible, labels['semantics'], free_label),
                    np.where(visible, labels['instances'], 0),
                )
            )
        rows = [('GT', gt)]
        for name, folder in preds:
            frames_pred = []
            for visible, info in zip(masks, frames):
                sem, inst = load_prediction(
                    prediction_path(folder, scene_token, info['token']), visible.shape, layout='ours'
                )
                frames_pred.append((np.where(visible, sem, free_label), np.where(visible, inst, 0)))
            rows.append((name, frames_pred))
        image = render_panoptic_sequence(rows, palette, free_label, scale=args.scale)
        path = osp.join(args.out, f'{frames[0].get("scene_name", scene_token)}.png')
        cv2.imwrite(path, image[:, :, ::-1])
        print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
