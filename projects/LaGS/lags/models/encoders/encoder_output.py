"""Typed results of the voxel encoders (``LatentGaussianEncoder``, ``COTREncoder``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor


@dataclass
class Gaussians:
    """The decoded Gaussians of all streams, concatenated along G in stream order.

    Attributes:
        means: (B, G, 3) centres, metres in the grid frame.
        scales: (B, G, 3) standard deviations, metres.
        rotations: (B, G, 4) unit quaternions (w, x, y, z).
        opacities: (B, G) in (0, 1).
        features: (B, G, C) splatted features e_i.
        semantic_logits: (B, G, K') class logits (K' excludes free when the encoder has a free class).
        stream_sizes: G_s of every stream, in stream order (sum = G).
        stream_names: the streams' config names, in the same order.
    """

    means: Tensor
    scales: Tensor
    rotations: Tensor
    opacities: Tensor
    features: Tensor
    semantic_logits: Tensor
    stream_sizes: list[int] = field(default_factory=list)
    stream_names: list[str] = field(default_factory=list)


@dataclass
class EncoderOutput:
    """What an encoder hands to the decoder and to its own loss.

    Attributes:
        voxel_feats: V (B, C, X, Y, Z), the final voxel features.
        occupancy: (B, X, Y, Z) splatted occupancy, eq. (1); None for dense encoders.
        semantic_probs: (B, K', X, Y, Z) splatted class probabilities times occupancy; None for dense
            encoders.
        gaussians: the decoded Gaussians; None for dense encoders.
        queries: refined per-stream features, each (B, G_s, C); None for dense encoders.
        coords: per-stream voxel centres of the queries, each (B, G_s, 3) metres; None for dense.
        coarse_feats: (B, G_c, C) refined features of the stream the decoder cross-attends to, and
        coarse_means: (B, G_c, 3) its decoded Gaussian centres (metres); both None when the encoder
            has no such stream (single stream, dense encoders).
        voxel_logits: (B, K, X, Y, Z) dense semantic logits of V from the merge's
            ``predict_semantics`` (the released ``voxel_predictor``); None when the merge has none.
    """

    voxel_feats: Tensor
    occupancy: Tensor | None = None
    semantic_probs: Tensor | None = None
    gaussians: Gaussians | None = None
    queries: list[Tensor] | None = None
    coords: list[Tensor] | None = None
    coarse_feats: Tensor | None = None
    coarse_means: Tensor | None = None
    voxel_logits: Tensor | None = None
