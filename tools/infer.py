"""Run LaGS over recorded scenes, frame by frame, as a robot would (``lags.apis.LaGSInferencer``).

``python tools/infer.py CONFIG [CHECKPOINT] (--ann-file INFOS | --frames DIR) --out DIR
[--layout ours|official] [--rerun FILE.rrd] [--device cpu|cuda] [--data-root DIR] [--max-frames N]
[--overwrite] [--cfg-options ...]``

- ``--ann-file``: an mmdet3d v2 info file (``tools/create_data.py``); scenes run in order of first
  appearance, frames by ``frame_idx`` / timestamp, each scene a new sequence. Image paths resolve
  against ``--data-root`` (default: the info file's folder), so no config edit is needed.
- ``--frames DIR``: every ``*.pkl`` info file in DIR (sorted), paths relative to DIR.
- Predictions: ``<out>/<scene>/<token>.npz`` in ``--layout`` (``save_prediction``; ``official``
  [Z, Y, X] only where that function takes a ``layout``), readable by
  ``tools/eval_predictions.py --layout <same>``. Latency per frame is printed, and a summary with the
  process's peak resident memory at the end.
- Without CHECKPOINT the config's fresh weights run (said loudly): for timing and plumbing only.
- A non-empty ``--out`` is refused (a second run would mix its files with the first's and
  ``eval_predictions.py`` would score the mix) unless ``--overwrite``, which removes the folder's
  prediction files (``<scene>/*.npz``) once the inputs are checked and the model is built.
  ``--max-frames`` must be >= 1; an info file without frames or without ``data_list`` is refused.
"""

from __future__ import annotations

import argparse
import glob
import inspect
import os
import os.path as osp
import resource
import statistics
import sys
import time

sys.path.insert(0, osp.dirname(osp.abspath(__file__)))
from _cli import add_inference_model_args, check_frame_count, exit_on_user_errors, hide_gpus_for_cpu

#: Layouts of prediction files: ours [X, Y, Z] with a marker, the authors' release [Z, Y, X]
#: ('official'), written where ``save_prediction`` takes a ``layout`` argument.
KNOWN_LAYOUTS = ('ours', 'official')
#: ru_maxrss is KiB on Linux.
KIB = 1024


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description='Online LaGS inference over recorded scenes')
    add_inference_model_args(parser)
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument('--ann-file', help='mmdet3d v2 info file (.pkl) of the scenes to run')
    src.add_argument('--frames', help='folder of per-scene info files (*.pkl) with their images')
    parser.add_argument('--out', required=True, help='folder for the predictions (<scene>/<token>.npz)')
    parser.add_argument('--layout', choices=KNOWN_LAYOUTS, default='ours', help='prediction file layout')
    parser.add_argument(
        '--rerun', help='also write a Rerun recording (.rrd) of the run (needs the vis extra)'
    )
    parser.add_argument('--data-root', help="folder image paths resolve against (default: the info file's)")
    parser.add_argument(
        '--max-frames', type=int, default=None, help='stop after this many frames (>= 1; default all)'
    )
    parser.add_argument(
        '--overwrite',
        action='store_true',
        help='allow a non-empty --out: its prediction files (<scene>/*.npz) are removed first, so the '
        'folder never mixes two runs',
    )
    return parser.parse_args(argv)


def prediction_files(out: str) -> list[str]:
    """The prediction files (``<scene>/<token>.npz``) already in ``out``."""
    return sorted(glob.glob(osp.join(glob.escape(out), '*', '*.npz')))


def check_out_dir(out: str, overwrite: bool) -> list[str]:
    """Refuses an --out that is a file, or a non-empty folder without --overwrite; returns the
    prediction files --overwrite will remove (nothing is removed here)."""
    if osp.exists(out) and not osp.isdir(out):
        raise SystemExit(f'error: --out {out!r} is a file, not a folder')
    if not osp.isdir(out) or not os.listdir(out):
        return []
    if not overwrite:
        old = prediction_files(out)
        raise SystemExit(
            f'error: --out {out!r} is not empty ({len(old)} prediction file(s), e.g. '
            f'{old[0] if old else sorted(os.listdir(out))[0]!r}): a second run would mix its files with '
            'these and eval_predictions.py would score the mix. Use a new folder, or --overwrite to '
            'remove the prediction files first'
        )
    return prediction_files(out)


def clear_predictions(out: str, files: list[str]) -> None:
    """Removes ``files`` (``<scene>/<token>.npz``) and the scene folders they leave empty."""
    for path in files:
        os.remove(path)
    for folder in sorted({osp.dirname(p) for p in files}):
        if not os.listdir(folder):
            os.rmdir(folder)


def _info_files(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(info file, data root) pairs to run, in order."""
    if args.ann_file:
        if not osp.isfile(args.ann_file):
            raise SystemExit(f'--ann-file {args.ann_file!r} does not exist')
        return [(args.ann_file, args.data_root or osp.dirname(osp.abspath(args.ann_file)))]
    if not osp.isdir(args.frames):
        raise SystemExit(f'--frames {args.frames!r} is not a folder')
    files = sorted(glob.glob(osp.join(args.frames, '*.pkl')))
    if not files:
        raise SystemExit(f'--frames {args.frames!r} holds no *.pkl info file')
    return [(f, args.data_root or args.frames) for f in files]


def writable_layouts(save_prediction) -> tuple[str, ...]:
    """The layouts ``save_prediction`` can write: all known ones when it takes ``layout``, else 'ours'."""
    return KNOWN_LAYOUTS if 'layout' in inspect.signature(save_prediction).parameters else ('ours',)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    hide_gpus_for_cpu(args.device)
    if not osp.isfile(args.config):
        raise SystemExit(f'config file {args.config!r} does not exist')
    if args.checkpoint is not None and not osp.isfile(args.checkpoint):
        raise SystemExit(f'checkpoint file {args.checkpoint!r} does not exist')
    check_frame_count(args.max_frames, '--max-frames')
    stale = check_out_dir(args.out, args.overwrite)
    from mmengine.utils import ProgressBar

    from lags.apis import FrameError, LaGSInferencer, scene_frames
    from lags.apis.inferencer import load_data_list
    from lags.evaluation.functional.prediction_io import prediction_path, save_prediction

    writable = writable_layouts(save_prediction)
    if args.layout not in writable:
        raise SystemExit(
            f'--layout {args.layout!r}: no writer for it yet (lags.evaluation.functional.prediction_io '
            f'writes {list(writable)}); use --layout ours'
        )
    layout_kw = {} if writable == ('ours',) else dict(layout=args.layout)
    frames = []
    for info_file, root in _info_files(args):
        try:
            frames += scene_frames(load_data_list(info_file), root)
        except (ValueError, FileNotFoundError) as exc:  # DataFileError is a ValueError
            raise SystemExit(f'error: {exc}') from None
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    t0 = time.perf_counter()
    with exit_on_user_errors():
        inferencer = LaGSInferencer(
            args.config, args.checkpoint, device=args.device, cfg_options=args.cfg_options
        )
    build_s = time.perf_counter() - t0
    # Only now, with every input checked and the model built: a refused run removes nothing.
    clear_predictions(args.out, stale)
    if args.checkpoint is None:
        print('NOTE: no checkpoint: running the fresh weights of the config (outputs are not meaningful)')
    recorder = None
    if args.rerun:
        from visualize_rerun import RerunRecorder

        recorder = RerunRecorder(args.rerun, inferencer)
    latencies = []
    bar = ProgressBar(len(frames))
    for i, frame in enumerate(frames):
        start = time.perf_counter()
        try:
            result = inferencer.step(frame, return_gaussians=recorder is not None)
        except FrameError as exc:
            raise SystemExit(
                f'error: frame {i + 1}/{len(frames)} ({frame.get("scene")}/{frame.get("token")}) '
                f'refused: {exc}'
            ) from None
        total = time.perf_counter() - start
        save_prediction(
            prediction_path(args.out, result['scene'], result['token']),
            result['pano_sem'],
            result['pano_inst'],
            **layout_kw,
        )
        if recorder is not None:
            recorder.log(frame, result)
        latencies.append(total)
        bar.update()
        print(
            f'\nframe {i + 1}/{len(frames)} {result["scene"]}/{result["token"]}: {total * 1e3:.0f} ms '
            f'(model {result["latency_s"] * 1e3:.0f} ms), {len(result["tracks"]["id"])} tracks',
            flush=True,
        )
    if recorder is not None:
        recorder.close()
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / KIB
    summary = dict(
        frames=len(frames),
        build_s=build_s,
        first_frame_s=latencies[0] if latencies else float('nan'),
        median_frame_s=statistics.median(latencies) if latencies else float('nan'),
        peak_rss_mib=peak_mib,
    )
    print(
        f'{len(frames)} frames -> {args.out} (layout {args.layout}); model built in {build_s:.1f} s; '
        'latency per '
        f'frame: first {summary["first_frame_s"]:.2f} s, median {summary["median_frame_s"]:.2f} s; '
        f'peak memory (RSS) {peak_mib:.0f} MiB; device {args.device}'
    )
    return summary


if __name__ == '__main__':
    main()
