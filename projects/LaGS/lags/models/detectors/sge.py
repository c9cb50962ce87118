"""SGE ("Streaming Gaussian Encoding", the authors' successor of LaGS): the detectors that carry the
encoder's persistent fine-Gaussian memory across frames (docs/sge.md).

- :class:`SGE` (the release's ``f1p7`` stage: single-frame decoding, the memory carried) and
  :class:`SGETracking` (``f3p5``: LaGS's tracking by attention, the memory carried) are :class:`LaGS` /
  :class:`LaGSTracking` with one slot more, :class:`SGEMemoryState`: the memory of the sequence, the
  grid pose and the time of the frame it was built in. :meth:`SGEStreamingMixin.encode_frame` hands
  the encoder (``SGEEncoder``) the memory and ``prev2cur = inv(grid2global_cur) @ grid2global_prev``
  (float64) and keeps the memory it returns (detached: no gradient crosses frames), so every frame
  of inference, of a clip's warm-up and of its supervised frames runs through it.
- The memory resets at the data's ``sequence_start``, at a time gap > ``max_time_gap`` seconds, and on
  ``sequence_state.reset()``; it never holds more than the encoder's fine budget (``encoder.budget``,
  release 8192).
- Training takes clips of ``warmup_frames + supervised`` frames (release: 8-frame clips, f1p7 7 + 1,
  f3p5 5 + 3). The warm-up frames run under ``torch.no_grad()`` with the model in ``eval()`` mode (BN
  running statistics fixed, no dropout; the former mode is put back after) and only build the
  memory; the leading padded duplicates of a clip at a sequence start (the same ``token``; the clip
  sampler repeats the scene's first frame, ``pad_sequence_start``) are skipped as the release skips
  them (:func:`first_warmup_frame`). Then the supervised frames train from the (detached) memory:
  ``SGE`` with the single-frame losses of each, ``SGETracking`` with LaGSTracking's clip training and
  fresh track queries.
- ``sequence_state`` (``reset`` / ``get_state`` / ``set_state``: the memory and, for ``SGETracking``,
  the tracker) is what ``LaGSInferencer`` saves and restores per stream.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from mmdet3d.registry import MODELS
from mmdet3d.structures import Det3DDataSample
from torch import Tensor

from ...structures.tracker_state import TrackerStateMixin
from ..encoders.encoder_output import EncoderOutput
from ..utils.sample_meta import grid_pose, meta, sequence_start, timestamp
from .common import check_rank
from .lags import LaGS
from .lags_tracking import LaGSTracking


def first_warmup_frame(tokens: Sequence[str], num_warmup: int) -> int:
    """Index of the first warm-up frame a clip runs (the release's rule for padded clips).

    A clip at a sequence start repeats the scene's first frame (the same ``token``); of those leading
    duplicates only the last runs. The release scans ``t = 0 .. num_warmup - 1`` for the first frame
    that differs from the next one; if every warm-up frame equals its successor (a clip whose
    supervised frame is the scene's first), it runs the last warm-up frame (a copy of that frame).

    Args:
        tokens: the clip's T sample tokens in order; num_warmup: the warm-up frames (< T).
    """
    if not 0 <= num_warmup < len(tokens):
        raise ValueError(
            f'a clip of {len(tokens)} frames cannot have {num_warmup} warm-up frames (need >= 1 more)'
        )
    for t in range(num_warmup):
        if tokens[t] != tokens[t + 1]:
            return t
    return max(num_warmup - 1, 0)


class SGEMemoryState(TrackerStateMixin):
    """The Gaussian memory one sequence carries between frames (one sample: SGE runs batch 1).

    Attributes:
        memory: the last frame's ``LaGSGaussianMemory`` (detached), None at a sequence start.
        pose: (4, 4) float64 grid2global of that frame; timestamp: its time in seconds.

    Args:
        max_time_gap: seconds between frames above which the memory resets (None: only the data's
            ``sequence_start`` resets it, as the release's evaluation).
    """

    state_attrs = ('memory', 'pose', 'timestamp')

    def __init__(self, max_time_gap: float | None = None) -> None:
        if max_time_gap is not None and not max_time_gap > 0:
            raise ValueError(f'max_time_gap must be > 0 seconds or None, got {max_time_gap}')
        self.max_time_gap = None if max_time_gap is None else float(max_time_gap)
        self.reset()

    def reset(self) -> None:
        """Starts a new sequence: no memory."""
        self.memory: Any = None
        self.pose: Tensor | None = None
        self.timestamp: float | None = None

    def time_gap(self, sample: Det3DDataSample) -> bool:
        """Whether ``sample`` comes more than ``max_time_gap`` seconds after the memory's frame."""
        if self.max_time_gap is None or self.timestamp is None:
            return False
        return timestamp(sample) - self.timestamp > self.max_time_gap

    def inputs(self, sample: Det3DDataSample, device: torch.device) -> tuple[Any, Tensor | None]:
        """(memory, prev2cur (4, 4) float64) for the frame ``sample``; resets first at a sequence
        start or a time gap, then both are None.

        Raises:
            ValueError: the frame is before the memory's frame within a sequence.
        """
        if sequence_start(sample) or self.time_gap(sample):
            self.reset()
        if self.memory is None:
            return None, None
        now = timestamp(sample)
        if now < self.timestamp:
            raise ValueError(
                f"SGE: frame {meta(sample, 'token')!r} at {now} s is before the memory's frame "
                f'({self.timestamp} s) within one sequence; frames must come in order, and a new sequence '
                'must be flagged with sequence_start=True'
            )
        # The previous grid frame -> the current one, in float64 (poses are global and large).
        prev2cur = torch.linalg.inv(grid_pose(sample)) @ self.pose
        return self.memory, prev2cur.to(device)

    def record(self, memory: Any, sample: Det3DDataSample) -> None:
        """Keeps the frame's memory (detached) with its pose and time."""
        self.memory = memory.detach() if hasattr(memory, 'detach') else memory
        self.pose, self.timestamp = grid_pose(sample), timestamp(sample)


class SGESequenceState:
    """``reset`` / ``get_state`` / ``set_state`` over everything an SGE model carries between frames:
    its memory and, for a tracking model, its tracker (what ``LaGSInferencer`` saves per stream)."""

    def __init__(self, memory: SGEMemoryState, tracker: Any = None) -> None:
        self.memory, self.tracker = memory, tracker

    def reset(self) -> None:
        self.memory.reset()
        if self.tracker is not None:
            self.tracker.reset()

    def get_state(self) -> dict[str, Any]:
        """A deep copy: ``{'memory': ..., 'tracker': ... (None without a tracker)}``."""
        tracker = None if self.tracker is None else self.tracker.get_state()
        return dict(memory=self.memory.get_state(), tracker=tracker)

    def set_state(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or set(state) != {'memory', 'tracker'}:
            got = sorted(state) if isinstance(state, Mapping) else type(state).__name__
            raise ValueError(
                f"SGE set_state needs a dict from get_state() with keys ['memory', 'tracker'], got {got}"
            )
        self.memory.set_state(state['memory'])
        if self.tracker is not None:
            self.tracker.set_state(state['tracker'])


class SGEStreamingMixin:
    """The memory slot, the warm-up and the clip input of :class:`SGE` / :class:`SGETracking` (put
    before the LaGS class in the bases)."""

    def _init_streaming(self, warmup_frames: int, max_time_gap: float | None) -> None:
        if int(warmup_frames) < 0:
            raise ValueError(f'warmup_frames must be >= 0, got {warmup_frames}')
        budget = getattr(self.encoder, 'budget', None)
        if not isinstance(budget, int):
            raise ValueError(
                f'{type(self).__name__} carries a Gaussian memory across frames: model.encoder must be a '
                f"streaming encoder with a fine budget (type='SGEEncoder'), got {type(self.encoder).__name__}"
            )
        self.warmup_frames = int(warmup_frames)
        # Explicit per-sequence state, not an nn.Module (nothing to learn or save).
        self.memory_state = SGEMemoryState(max_time_gap)

    @property
    def memory_budget(self) -> int:
        """The most Gaussians the memory may hold: the encoder's fine budget (release 8192)."""
        return int(self.encoder.budget)

    @property
    def sequence_state(self) -> SGESequenceState:
        """The memory and the tracker (if any) as one ``reset`` / ``get_state`` / ``set_state`` object."""
        return SGESequenceState(self.memory_state, self.tracker)

    # ------------------------------------------------------------------ one frame
    def encode_frame(
        self, imgs: Tensor, samples: Sequence[Det3DDataSample], **encoder_inputs
    ) -> tuple[list[Tensor], Tensor, EncoderOutput]:
        """:meth:`LaGS.encode_frame` with the sequence's memory: the encoder gets the memory and
        ``prev2cur`` (None at a sequence start / time gap), and its new memory is kept."""
        if len(samples) != 1 or imgs.shape[0] != 1:
            raise ValueError(
                f'{type(self).__name__} carries one Gaussian memory, so it runs one frame of one sample at a '
                f'time, got a batch of {len(samples)}: set test_dataloader.batch_size=1 '
                '(LaGSSceneSequentialSampler keeps scenes in order)'
            )
        if encoder_inputs:
            raise ValueError(
                f'{type(self).__name__} gives the encoder its memory itself, got {sorted(encoder_inputs)}'
            )
        sample = samples[0]
        memory, prev2cur = self.memory_state.inputs(sample, imgs.device)
        img_feats, depth, enc = super().encode_frame(imgs, samples, memory=memory, prev2cur=prev2cur)
        new = getattr(enc, 'memory', None)
        if isinstance(new, (list, tuple)):
            new = new[0]
        if new is None:
            raise ValueError(f'{type(self.encoder).__name__} returned no memory (EncoderOutput.memory)')
        if len(new) > self.memory_budget:
            raise ValueError(
                f'{type(self.encoder).__name__} returned a memory of {len(new)} Gaussians, more than its '
                f'budget {self.memory_budget}'
            )
        self.memory_state.record(new, sample)
        return img_feats, depth, enc

    # ------------------------------------------------------------------ training
    def clips(self, batch_inputs_dict: dict) -> Tensor:
        """``inputs['imgs']`` checked to be clips (B, T, N, 3, H, W) with T > ``warmup_frames``."""
        imgs = check_rank(batch_inputs_dict['imgs'], 6, type(self).__name__)
        if imgs.shape[1] <= self.warmup_frames:
            raise ValueError(
                f'{type(self).__name__} trains on clips of warmup_frames={self.warmup_frames} + at least one '
                f'supervised frame, got clips of {imgs.shape[1]} frames: set the dataset num_frames to '
                'warmup + supervised frames'
            )
        return imgs

    def warmup(self, imgs: Tensor, clip: Sequence[Det3DDataSample]) -> int:
        """Builds the memory from the clip's warm-up frames; returns the first supervised frame's index.

        Resets the memory, then runs the warm-up frames from :func:`first_warmup_frame` on under
        ``torch.no_grad()`` in ``eval()`` mode (only image, lifting, voxel and encoder stages), and puts
        the model's former train / eval mode back (frozen modules stay in eval).

        Args:
            imgs: (T, N, 3, H, W) the clip's images; clip: its T data samples.
        """
        if not isinstance(clip, (list, tuple)) or len(clip) != len(imgs):
            raise ValueError(f'a clip of {len(imgs)} frames needs a list of {len(imgs)} data samples')
        self.memory_state.reset()
        num = self.warmup_frames
        if num == 0:
            return 0
        start = first_warmup_frame([meta(s, 'token') for s in clip], num)
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                for t in range(start, num):
                    self.encode_frame(imgs[t : t + 1], [clip[t]])
        finally:
            self.train(was_training)
        return num


@MODELS.register_module()
class SGE(SGEStreamingMixin, LaGS):
    """SGE's single-frame stage (the release's ``f1p7``): LaGS with the encoder's Gaussian memory
    carried across frames (track queries are fresh every frame; the memory is not).

    Training takes clips (``inputs['imgs']`` (B, T, N, 3, H, W), ``LaGSClipDataPreprocessor``, a dataset
    with ``num_frames = warmup_frames + 1`` and ``pad_sequence_start=True``); each sample's warm-up frames
    build the memory (:meth:`warmup`), then every later frame gets LaGS's single-frame losses (release:
    the last frame only), averaged over samples and supervised frames. Inference runs frame by frame
    (batch 1, scenes in order). See the module docstring.

    Args:
        warmup_frames: no-grad warm-up frames of a training clip (release f1p7: 7).
        max_time_gap: seconds between frames above which the memory resets (None: only at the data's
            ``sequence_start``, the release).
        **kwargs: :class:`LaGS` arguments; ``encoder`` must be a streaming encoder (``SGEEncoder``).
    """

    def __init__(self, warmup_frames: int = 0, max_time_gap: float | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self._init_streaming(warmup_frames, max_time_gap)

    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict[str, Tensor]:
        """Losses of B clips (``data_samples``: B lists of T samples): warm-up, then the single-frame
        losses of every supervised frame."""
        imgs = self.clips(batch_inputs_dict)
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        try:
            for b in range(bsz):
                clip = batch_data_samples[b]
                first = self.warmup(imgs[b], clip)
                for t in range(first, num_frames):
                    out = self.forward_frame(imgs[b, t : t + 1], [clip[t]])
                    for key, value in self.frame_losses(out, [clip[t]])[0].items():
                        totals[key] = totals.get(key, 0.0) + value / (bsz * (num_frames - first))
        finally:
            self.memory_state.reset()  # a training clip's memory never reaches another sequence
        return totals


@MODELS.register_module()
class SGETracking(SGEStreamingMixin, LaGSTracking):
    """SGE's tracking stage (the release's ``f3p5``): :class:`LaGSTracking` with the encoder's Gaussian
    memory carried across frames.

    Training: each clip's warm-up frames build the memory (:meth:`warmup`), then the remaining frames
    (release: 3) train as :meth:`LaGSTracking.iter_clip` does, with fresh track queries; losses are
    averaged over samples and supervised frames. Inference: as LaGSTracking, the memory carried; a
    time gap > ``max_time_gap`` also restarts the tracker (it is a new sequence).

    Args:
        warmup_frames: no-grad warm-up frames of a training clip (release f3p5: 5).
        max_time_gap: as :class:`SGE`.
        **kwargs: :class:`LaGSTracking` arguments.
    """

    def __init__(self, warmup_frames: int = 0, max_time_gap: float | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self._init_streaming(warmup_frames, max_time_gap)

    def loss(self, batch_inputs_dict: dict, batch_data_samples: list, **kwargs) -> dict[str, Tensor]:
        """Losses of B clips: warm-up, then LaGSTracking's clip losses of the supervised frames."""
        imgs = self.clips(batch_inputs_dict)
        bsz, num_frames = imgs.shape[:2]
        totals: dict[str, Tensor] = {}
        try:
            for b in range(bsz):
                clip = list(batch_data_samples[b])
                first = self.warmup(imgs[b], clip)
                for _, losses in self.iter_clip(imgs[b, first:], clip[first:]):
                    for key, value in losses.items():
                        totals[key] = totals.get(key, 0.0) + value / (bsz * (num_frames - first))
        finally:
            self.memory_state.reset()
        return totals

    def predict_frame(self, imgs: Tensor, samples: list[Det3DDataSample]) -> tuple[list[dict], EncoderOutput]:
        """:meth:`LaGSTracking.predict_frame` with the memory; a time gap restarts the tracker too."""
        if len(samples) == 1 and self.memory_state.time_gap(samples[0]):
            self.tracker.reset()  # the memory resets itself in encode_frame
        return super().predict_frame(imgs, samples)
