"""COTR-style dense voxel encoder: the baseline the latent Gaussian encoder is compared with."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec
from ..layers import project_points
from ..utils import inject_shared
from .encoder_output import EncoderOutput
from .voxel_to_gaussian_sampler import voxel_centres

# COTR's upsampling path: the 256-channel compact grid enters at the coarsest level.
COTR_MERGE = dict(
    main_level=2, decoder_channels=(256, 128, 256), up_channels=(64, 128), kernel_sizes=(1, 3, 3)
)


@MODELS.register_module()
class COTREncoder(BaseModule):
    """Dense baseline: every voxel of a compact grid is a query (COTR, Ma et al. 2024).

    The compact grid is pyramid level ``compact_level`` (paper config V2, 50 x 50 x 4) lifted to C by
    a 1x1x1 conv; ``num_layers`` :class:`LaGSCOTRVoxelLayer` (3D deformable self-attention, spatial
    cross-attention, FFN) refine it; :class:`VoxelUNetMerge` upsamples it with transposed-conv skips
    through the pyramid to V. Same call and output type as :class:`LatentGaussianEncoder` (an
    :class:`EncoderOutput` with only ``voxel_feats``; :meth:`loss` is empty), so it is a drop-in in the
    same config slot; it provides no coarse Gaussians, so the decoder needs
    ``with_gaussian_attn=False`` (checked when the detector is built).

    Args:
        in_channels (int): channels of the compact pyramid level (paper: 96).
        compact_level (int): pyramid level used as the compact grid.
        num_layers (int): encoder depth (the gray row of the paper's ablation: 1).
        embed_dims (int): C.
        layer (dict | None): :class:`LaGSCOTRVoxelLayer` overrides.
        pos_embed (dict | None): :class:`LaGSFourierPositionalEncoding` overrides.
        merge (dict | None): :class:`VoxelUNetMerge` config; None: COTR's (compact grid at level 2).
        img_levels (Sequence[int]): FPN levels used by the cross-attention.
        grid (GridSpec | dict): the voxel grid (the detector fills it in from ``model.grid``).
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        in_channels: int = 96,
        compact_level: int = 2,
        num_layers: int = 1,
        embed_dims: int = 256,
        layer: dict | None = None,
        pos_embed: dict | None = None,
        merge: dict | None = None,
        img_levels: Sequence[int] = (0,),
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_layers < 1:
            raise ValueError(f'num_layers must be >= 1, got {num_layers}')
        self.compact_level = compact_level
        self.img_levels = tuple(img_levels)
        self.grid = GridSpec.coerce(grid)
        self.input_proj = nn.Conv3d(in_channels, embed_dims, 1)
        self.pos_embed = MODELS.build(
            inject_shared(pos_embed, 'LaGSFourierPositionalEncoding', embed_dims=embed_dims, grid=self.grid)
        )
        layer_shared = {'embed_dims': embed_dims, 'num_levels': len(self.img_levels), '?grid': self.grid}
        self.layers = nn.ModuleList(
            MODELS.build(inject_shared(layer, 'LaGSCOTRVoxelLayer', **layer_shared))
            for _ in range(num_layers)
        )
        merge_cfg = dict(COTR_MERGE, main_level=compact_level) if merge is None else merge
        self.merge = MODELS.build(inject_shared(merge_cfg, 'VoxelUNetMerge', main_channels=embed_dims))

    @property
    def provides_coarse_gaussians(self) -> bool:
        """The dense encoder has no Gaussians for the decoder to attend to."""
        return False

    def forward(
        self,
        pyramid: Sequence[Tensor],
        img_feats: Sequence[Tensor],
        lidar2img: Tensor,
        img_shape: Sequence[int],
        generator: torch.Generator | None = None,
    ) -> EncoderOutput:
        """Encode (arguments as :meth:`LatentGaussianEncoder.forward`; ``generator`` is unused).

        Returns:
            EncoderOutput: ``voxel_feats`` V (B, C, X, Y, Z); every Gaussian field is None.
        """
        if len(pyramid) <= self.compact_level:
            raise ValueError(f'pyramid has {len(pyramid)} levels, compact_level={self.compact_level}')
        imgs = [img_feats[i] for i in self.img_levels]
        compact = self.input_proj(pyramid[self.compact_level])
        b, c = compact.shape[:2]
        shape = tuple(compact.shape[2:])
        flat = torch.arange(compact[0, 0].numel(), device=compact.device)
        coords = voxel_centres(flat, shape, self.grid.range).to(compact.dtype).expand(b, -1, -1)
        pos = self.pos_embed(coords)
        ref01 = self.pos_embed.normalise(coords)
        # The voxels do not move: their image reference points are computed once for all layers.
        ref_points, ref_valid = project_points(coords, lidar2img, img_shape)
        x = compact.flatten(2).transpose(1, 2)
        for layer in self.layers:
            x = layer(x, pos, ref01, shape, imgs, ref_points, ref_valid)
        compact = x.transpose(1, 2).reshape(b, c, *shape)
        return EncoderOutput(voxel_feats=self.merge(compact, pyramid))

    def loss(self, encoder_out: EncoderOutput, batch_data_samples: Sequence) -> dict[str, Tensor]:
        """The dense baseline has no auxiliary encoder loss: an empty dict."""
        return {}
