"""CTVIS's contrastive association loss (Ying et al., ICCV 2023), written from its paper.

Each anchor embedding q (an instance query of a clip frame, matched to GT id g) is contrasted with
the keys of the other frames of the clip (memory-bank embeddings of every matched query): keys with
GT id g are positives k+, the others negatives k-, and

    L(q) = log(1 + sum_{k+} sum_{k-} exp(q . k- - q . k+)),

averaged over the anchors that have at least one positive and one negative (the multi-positive
form of the InfoNCE loss used by IDOL and CTVIS). Dot products are divided by ``temperature``;
``normalize`` makes them cosine similarities (what the associator compares at inference).
"""

from __future__ import annotations

import torch
from mmdet3d.registry import MODELS
from torch import Tensor, nn


@MODELS.register_module()
class CTVISContrastiveLoss(nn.Module):
    """Multi-positive contrastive loss over (anchor, key) embeddings labelled by GT ids.

    Args:
        loss_weight: scale of the loss.
        temperature: divides every dot product (1.0: raw dot products, as CTVIS).
        normalize: L2-normalise anchors and keys first.
    """

    def __init__(self, loss_weight: float = 1.0, temperature: float = 1.0, normalize: bool = False) -> None:
        super().__init__()
        if temperature <= 0:
            raise ValueError(f'CTVISContrastiveLoss: temperature must be positive, got {temperature}')
        self.loss_weight, self.temperature, self.normalize = (
            float(loss_weight),
            float(temperature),
            bool(normalize),
        )

    def forward(self, anchors: Tensor, anchor_ids: Tensor, keys: Tensor, key_ids: Tensor) -> Tensor:
        """The loss, a scalar.

        Args:
            anchors: (N, C) anchor embeddings; anchor_ids: (N,) their GT ids.
            keys: (M, C) key embeddings; key_ids: (M,) their GT ids.

        Returns:
            ``loss_weight`` * the mean of L(q) over anchors with a positive and a negative key (0,
            still in the graph, when there is none).
        """
        if anchors.dim() != 2 or keys.dim() != 2 or anchors.shape[1] != keys.shape[1]:
            raise ValueError(
                f'anchors (N, C) and keys (M, C) needed, got {tuple(anchors.shape)} and {tuple(keys.shape)}'
            )
        if anchor_ids.shape != anchors.shape[:1] or key_ids.shape != keys.shape[:1]:
            raise ValueError(
                f'anchor_ids {tuple(anchor_ids.shape)} / key_ids {tuple(key_ids.shape)} must be '
                f'({len(anchors)},) / ({len(keys)},)'
            )
        if self.normalize:
            anchors = nn.functional.normalize(anchors, dim=1)
            keys = nn.functional.normalize(keys, dim=1)
        sim = anchors @ keys.T / self.temperature  # (N, M)
        pos = anchor_ids[:, None] == key_ids[None]
        neg = ~pos
        usable = pos.any(1) & neg.any(1)
        if not bool(usable.any()):
            return anchors.sum() * 0.0 + keys.sum() * 0.0
        # (N, M+, M-) differences q.k- - q.k+ over every positive / negative pair, via masking.
        diff = sim[:, None, :] - sim[:, :, None]  # [n, p, m] = sim[n, m] - sim[n, p]
        pair = pos[:, :, None] & neg[:, None, :]
        # log(1 + sum exp(d)) = logsumexp over {0} U {d}
        flat = torch.where(pair, diff, torch.full_like(diff, float('-inf'))).flatten(1)
        zero = flat.new_zeros(len(flat), 1)
        per_anchor = torch.logsumexp(torch.cat([zero, flat], 1), 1)
        return self.loss_weight * per_anchor[usable].mean()
