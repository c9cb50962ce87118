"""The streaming Gaussian encoder of SGE (the authors' successor of LaGS, docs/sge.md).

SGE keeps LaGS's voxel side, query projections and hierarchical transformer (both streams still run
through every layer) but makes the fine Gaussians a persistent memory across frames: each frame the
previous frame's fine Gaussians are aged, ego-motion compensated and pruned, the budget is refilled
with fresh samples, and only the fine stream is decoded into Gaussians and splatted. The decoder's
keypoints are the raw last-layer coarse queries at their sampled voxel centres (the coarse stream
has no Gaussian heads).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn

from ..utils import inject_shared
from ..utils.sample_meta import stack_field
from .encoder_output import EncoderOutput
from .latent_gaussian_encoder import LatentGaussianEncoder

#: The release's fine-query budget split: at least this many fresh samples every frame.
RELEASED_MIN_FRESH = 2048


@dataclass
class SGEEncoderOutput(EncoderOutput):
    """:class:`EncoderOutput` plus the streaming state of one frame.

    Attributes:
        memory: per sample, the frame's fine Gaussians as a ``LaGSGaussianMemory`` (P = the fine
            budget): last-layer queries, decoded Gaussians, logits, age (0 fresh), confidence
            (after this frame's update), instance ids (carried; -1 fresh); detached (the next frame
            starts from it without a graph).
        fresh_mask: (B, P) bool, True for the Gaussians sampled fresh this frame (serialized order, the
            order of ``gaussians``).
        in_fov: (B, P) bool, the centre projects into >= 1 camera with depth > ``fov_min_depth``.
        num_temporal: per sample, how many Gaussians came from the memory.
        lidar2img: (B, N, 4, 4) the frame's grid-to-image projections and
        img_shape: (H, W) pixels (for the depth-rendering loss).
    """

    memory: list | None = None
    fresh_mask: Tensor | None = None
    in_fov: Tensor | None = None
    num_temporal: list[int] | None = None
    lidar2img: Tensor | None = None
    img_shape: tuple[int, int] | None = None


@MODELS.register_module()
class SGEEncoder(LatentGaussianEncoder):
    """:class:`LatentGaussianEncoder` with a persistent fine-Gaussian memory (SGE).

    Per frame and sample, with the previous frame's memory M (fine stream ``memory_stream``):

    1. M's age + 1, ``ego_motion(M, prev2cur)`` (geometry by the relative pose; the feature-aware
       module also updates the queries), ``pruning(M)`` (range, confidence, random top-k: at most
       ``budget - min_fresh`` survive);
    2. ``max(budget - len(M), 0)`` fresh fine voxels are sampled from the stream's level (the LaGS
       sampler, unchanged) and projected; the merged set ``[temporal, fresh]`` (temporal queries are
       the stored last-layer queries at the stored decoded centres) is serialized along the curve,
       and the coarse stream is sampled fresh as in LaGS;
    3. the transformer refines both streams; only ``decode_streams`` (release: the fine stream) are
       decoded by their Gaussian heads and splatted;
    4. the decoded fine Gaussians become the new memory (fresh age 0 and confidence 0), their
       confidence is updated by ``confidence`` with the FoV test.

    ``memory=None`` (a sequence start) samples the whole budget fresh. The decoder's keypoints are
    the coarse stream's raw last-layer queries (``keypoint_feats='query'``) at its sampled centres
    (``keypoint_coords='sampled'``): it has no Gaussian head.

    Args:
        memory_stream (str): the stream with the memory (release: ``'fine'``); its ``num_points`` is
            the budget (8192).
        decode_streams (Sequence[str]): the streams decoded into Gaussians (release: ``('fine',)``);
            ``heads.{i}`` is the head of ``decode_streams[i]``.
        min_fresh (int): fresh samples at least (release 2048); the pruning must keep at most
            ``budget - min_fresh``.
        ego_motion (dict): the compensation (``LaGSFeatureAwareEMC``, release; ``LaGSIdentityEMC``:
            geometry only). ``embed_dims`` is injected where the module takes it.
        pruning (dict): ``LaGSGaussianPruning`` config (release values in configs/_base_/models/sge.py).
        confidence (dict | None): ``LaGSOpacityConfidence`` config (``num_classes``, the Gaussian
            classes, is injected where the module takes it); None: no confidence (it stays 0, the
            release's opacity-pruning ablation).
        fov_min_depth (float): metres in front of a camera a centre must be to count as in view (1.0).
        loss_gaussian_depth (dict | None): ``LaGSGaussianDepthLoss`` (release weight 1.0) on the decoded
            fine Gaussians against the LiDAR depth; None: off.
        loss_gaussian_fov (dict | None): ``LaGSGaussianFoVLoss`` (release weight 0.1) on the fresh
            Gaussians; None: off.
        detach_memory (bool): the output memory holds no graph (release: detached between frames).
        **kwargs: :class:`LatentGaussianEncoder` arguments.
    """

    output_type = SGEEncoderOutput

    def __init__(
        self,
        *args,
        memory_stream: str = 'fine',
        decode_streams: Sequence[str] = ('fine',),
        min_fresh: int = RELEASED_MIN_FRESH,
        ego_motion: dict | None = None,
        pruning: dict | None = None,
        confidence: dict | None = None,
        fov_min_depth: float = 1.0,
        loss_gaussian_depth: dict | None = None,
        loss_gaussian_fov: dict | None = None,
        detach_memory: bool = True,
        keypoint_feats: str = 'query',
        **kwargs,
    ) -> None:
        super().__init__(*args, keypoint_feats=keypoint_feats, **kwargs)
        decode_streams = tuple(str(s) for s in decode_streams)
        unknown = [s for s in (*decode_streams, memory_stream) if s not in self.stream_names]
        if unknown or not decode_streams or len(set(decode_streams)) != len(decode_streams):
            raise ValueError(
                f'decode_streams={decode_streams} and memory_stream={memory_stream!r} must name distinct '
                f'streams of {self.stream_names}'
            )
        if memory_stream not in decode_streams:
            raise ValueError(
                f'memory_stream={memory_stream!r} must be decoded (decode_streams={decode_streams})'
            )
        if self.coarse_stream is not None and self.coarse_stream not in decode_streams:
            if self.keypoint_feats != 'query' or self.keypoint_coords != 'sampled':
                raise ValueError(
                    f'the coarse stream {self.coarse_stream!r} is not decoded, so its keypoints can only be '
                    "the raw queries at the sampled centres: keypoint_feats='query', keypoint_coords="
                    f"'sampled' (got {self.keypoint_feats!r}, {self.keypoint_coords!r})"
                )
        self.decode_streams = decode_streams
        self.memory_stream = memory_stream
        # Only the decoded streams keep a Gaussian head (the release removes the coarse decoders).
        self.heads = nn.ModuleList(self.heads[self.stream_names.index(s)] for s in decode_streams)
        mem_idx = self.stream_names.index(memory_stream)
        self.budget = int(self.samplers[mem_idx].num_points)
        if not 0 <= min_fresh <= self.budget:
            raise ValueError(f'min_fresh={min_fresh} must be in [0, budget={self.budget}]')
        self.min_fresh = int(min_fresh)
        self.fov_min_depth = float(fov_min_depth)
        self.detach_memory = detach_memory
        self.ego_motion = MODELS.build(
            inject_shared(ego_motion, 'LaGSFeatureAwareEMC', **{'?embed_dims': self.embed_dims})
        )
        self.pruning = MODELS.build(inject_shared(pruning, 'LaGSGaussianPruning'))
        max_kept = getattr(self.pruning, 'max_kept', None)
        if max_kept is not None and max_kept > self.budget - self.min_fresh:
            raise ValueError(
                f'pruning.max_kept={max_kept} exceeds budget - min_fresh = {self.budget} - {self.min_fresh}: '
                'the memory would leave fewer fresh samples than min_fresh'
            )
        num_sem = self.num_classes - (self.free_class is not None)
        self.confidence = None
        if confidence is not None:
            self.confidence = MODELS.build(
                inject_shared(confidence, 'LaGSOpacityConfidence', **{'?num_classes': num_sem})
            )
        self.loss_gaussian_depth = (
            None if loss_gaussian_depth is None else MODELS.build(dict(loss_gaussian_depth))
        )
        self.loss_gaussian_fov = None if loss_gaussian_fov is None else MODELS.build(dict(loss_gaussian_fov))

    # ---------------------------------------------------------------------------------- helpers
    def _sample(self, stream: int, volume: Tensor, num: int, generator) -> dict[str, Tensor]:
        """``num`` fresh samples of one stream's sampler (its ``num_points`` set for this call)."""
        sampler = self.samplers[stream]
        saved = sampler.num_points
        sampler.num_points = max(int(num), 1)
        try:
            sample = sampler(volume, generator=generator)
        finally:
            sampler.num_points = saved
        if num == 0:  # the sampler takes at least one point
            sample = {k: v[:, :0] for k, v in sample.items()}
        return sample

    def _previous(self, memory, prev2cur: Tensor | None, b: int, generator):
        """Sample ``b``'s memory aged, compensated and pruned (None: no memory)."""
        mem = memory[b]
        if mem is None or len(mem) == 0:
            return None
        if prev2cur is None:
            raise ValueError('SGEEncoder: a memory was given without prev2cur (the previous -> current pose)')
        pose = prev2cur[b] if prev2cur.dim() == 3 else prev2cur
        if pose.shape != (4, 4):
            raise ValueError(f'prev2cur must be (4, 4) or (B, 4, 4), got {tuple(prev2cur.shape)}')
        mem = mem.replace(age=mem.age + 1)
        mem = self.ego_motion(mem, pose.double())
        return self.pruning(mem, generator=generator)

    # ---------------------------------------------------------------------------------- forward
    def forward(
        self,
        pyramid: Sequence[Tensor],
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
        generator: torch.Generator | None = None,
        img_padding: Sequence[int] = (0, 0, 0, 0),
        memory=None,
        prev2cur: Tensor | None = None,
    ) -> SGEEncoderOutput:
        """Encode one frame with the previous frame's memory.

        Args:
            pyramid, img_feats, lidar2img, img_shape, generator, img_padding: as
                :meth:`LatentGaussianEncoder.forward`.
            memory: the previous frame's ``LaGSGaussianMemory`` (batch 1), a list of B of them (None
                entries: a sequence start), or None (all samples start a sequence).
            prev2cur (Tensor | None): (4, 4) or (B, 4, 4) float64 previous-grid -> current-grid
                transform; needed with a memory.

        Returns:
            SGEEncoderOutput: as LaGS's (Gaussians of the decoded streams only), plus ``memory``,
            ``fresh_mask``, ``in_fov``, ``num_temporal``.
        """
        from ...structures.gaussian_memory import NO_INSTANCE_ID, LaGSGaussianMemory
        from ..temporal.visibility import in_camera_fov

        self._check_levels(pyramid, img_feats)
        batch = pyramid[0].shape[0]
        if memory is None or isinstance(memory, LaGSGaussianMemory):
            memory = [memory] * batch if memory is None or batch == 1 else None
            if memory is None:
                raise ValueError(f'one memory was given for a batch of {batch}: pass a list of {batch}')
        if len(memory) != batch:
            raise ValueError(f'memory has {len(memory)} entries for a batch of {batch}')
        mem_idx = self.stream_names.index(self.memory_stream)
        queries, coords = [], []
        prev_state = []  # per sample: the aged, compensated, pruned memory (None: a sequence start)
        for s, level in enumerate(self.stream_levels):
            if s != mem_idx:
                query, coord = self._fresh_queries(s, pyramid[level], generator)
                queries.append(query)
                coords.append(coord)
                continue
            per_q, per_c, per_fresh = [], [], []
            for b in range(batch):
                kept = self._previous(memory, prev2cur, b, generator)
                n_prev = 0 if kept is None else len(kept)
                if n_prev > self.budget - self.min_fresh:
                    raise ValueError(
                        f'the pruned memory holds {n_prev} Gaussians, more than budget - min_fresh = '
                        f'{self.budget - self.min_fresh}'
                    )
                sample = self._sample(s, pyramid[level][b : b + 1], max(self.budget - n_prev, 0), generator)
                fresh_q = self.query_projs[s](sample['feats'])[0]
                q, c = fresh_q, sample['coords'][0].to(fresh_q.dtype)
                if kept is not None:
                    q = torch.cat([kept.query.to(q.dtype), q], 0)
                    c = torch.cat([kept.means.to(c.dtype), c], 0)
                per_q.append(q)
                per_c.append(c)
                per_fresh.append(torch.arange(q.shape[0], device=q.device) >= n_prev)
                prev_state.append(kept)
            sizes = {q.shape[0] for q in per_q}
            if len(sizes) != 1:
                raise ValueError(f'the samples of the batch have different fine query counts {sorted(sizes)}')
            query, coord, fresh = torch.stack(per_q), torch.stack(per_c), torch.stack(per_fresh)
            # source: index into [temporal, fresh] of every serialized query
            query, coord, source = self._serialize(query, coord)
            queries.append(query)
            coords.append(coord)
            fresh_mask = fresh.gather(1, source)
        out, decoded = self._encode(
            queries, coords, pyramid, img_feats, lidar2img, img_shape, img_padding, self.decode_streams
        )
        queries = out.queries
        # The new memory: the decoded memory-stream Gaussians with carried age / confidence / ids.
        fine = decoded[self.memory_stream]
        img_hw = tuple(int(v) for v in img_shape[:2])
        new_memory, in_fov = [], []
        for b in range(batch):
            kept = prev_state[b]
            src = source[b]
            n = src.shape[0]
            dev = src.device
            age = torch.zeros(n, dtype=torch.long, device=dev)
            conf = torch.zeros(n, dtype=fine['opacities'].dtype, device=dev)
            n_prev = 0 if kept is None else len(kept)
            # fresh Gaussians: age 0, confidence 0, no instance id; the temporal ones carry theirs
            ids = torch.full((n,), NO_INSTANCE_ID, dtype=torch.long, device=dev)
            if kept is not None:
                age_all = torch.cat([kept.age.to(dev), age[n_prev:]])
                conf_all = torch.cat([kept.confidence.to(conf), conf[n_prev:]])
                ids_all = torch.cat([kept.ids.to(dev), ids[n_prev:]])
            else:
                age_all, conf_all, ids_all = age, conf, ids
            age, conf, ids = age_all[src], conf_all[src], ids_all[src]
            mem = LaGSGaussianMemory(
                query=queries[mem_idx][b],
                means=fine['means'][b],
                scales=fine['scales'][b],
                rotations=fine['rotations'][b],
                opacities=fine['opacities'][b],
                logits=fine['semantic_logits'][b],
                age=age,
                confidence=conf,
                ids=ids,
            )
            if self.detach_memory:
                mem = mem.detach()
            with torch.no_grad():
                visible = in_camera_fov(
                    mem.means.detach(), lidar2img[b], img_hw, min_depth=self.fov_min_depth
                )
                if self.confidence is not None:
                    mem = self.confidence(mem, visible)
            new_memory.append(mem)
            in_fov.append(visible)
        return dataclasses.replace(
            out,
            memory=new_memory,
            fresh_mask=fresh_mask,
            in_fov=torch.stack(in_fov),
            num_temporal=[0 if k is None else len(k) for k in prev_state],
            lidar2img=lidar2img,
            img_shape=img_hw,
        )

    # ---------------------------------------------------------------------------------- losses
    def loss(self, encoder_out: EncoderOutput, batch_data_samples: Sequence) -> dict[str, Tensor]:
        """LaGS's encoder losses plus, when configured, ``loss_gaussian_depth`` (the decoded memory-stream
        Gaussians rendered to depth against each sample's ``gt_depth`` (N, H, W) m, from
        ``LaGSPointsToDepth``) and ``loss_gaussian_fov`` (opacity outside every camera's view, over the
        fresh Gaussians)."""
        losses = super().loss(encoder_out, batch_data_samples)
        if self.loss_gaussian_depth is None and self.loss_gaussian_fov is None:
            return losses
        if not isinstance(encoder_out, SGEEncoderOutput) or encoder_out.fresh_mask is None:
            raise ValueError('SGEEncoder.loss needs the SGEEncoderOutput of SGEEncoder.forward')
        g = encoder_out.gaussians
        names = list(g.stream_names)
        start = sum(g.stream_sizes[: names.index(self.memory_stream)])
        sl = slice(start, start + g.stream_sizes[names.index(self.memory_stream)])
        if self.loss_gaussian_depth is not None:
            from ..view_transformers.lss_view_transformer import pad_depth_to

            dev = g.means.device
            gt_depth = stack_field(batch_data_samples, 'gt_depth', dev, 'LaGSPointsToDepth')
            gt_depth = pad_depth_to(gt_depth, encoder_out.img_shape)
            losses['loss_gaussian_depth'] = self.loss_gaussian_depth(
                g.means[:, sl],
                g.scales[:, sl],
                g.rotations[:, sl],
                g.opacities[:, sl],
                encoder_out.lidar2img,
                encoder_out.img_shape,
                gt_depth,
            )
        if self.loss_gaussian_fov is not None:
            fresh = encoder_out.fresh_mask
            losses['loss_gaussian_fov'] = self.loss_gaussian_fov(
                g.opacities[:, sl][fresh], encoder_out.in_fov.to(fresh.device)[fresh]
            )
        return losses
