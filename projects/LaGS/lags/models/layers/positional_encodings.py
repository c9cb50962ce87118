"""The model's positional encodings, in one place.

Three kinds of fixed features, each followed (in the registered modules) by a learned 2-layer MLP:

- **sine features of points** (:func:`sine_encoding`): per axis, channel ``i`` of ``num_feats`` is
  ``sin`` (even ``i``) or ``cos`` (odd ``i``) of ``x * scale / temperature ** (2 (i // 2) / num_feats)``;
  the query / keypoint embeddings of the encoder and the decoders (:class:`LaGSKeypointSineEncoding`);
- **Fourier features of points** (:func:`fourier_features`, octaves ``2**k``):
  :class:`LaGSFourierPositionalEncoding` of the dense (COTR) encoder;
- **image-token encodings** of multi-camera feature maps: the sine features of the cumulative
  (camera, row, column) index of the valid cells (:func:`multiview_sine_features`,
  :class:`LaGSMultiViewSineEncoding`), and the PETR-style frustum of every cell's camera ray
  (:func:`ray_points`, :class:`CameraRayEncoding`).

The released model has one image-token encoding of each kind and uses it in the encoder transformer and
in the tracking head; the two uses keep their own registered names only because the converted
checkpoints store their MLPs under different keys (``mlp.{0,2}`` in the encoder, ``encoder.{0,2}`` in the
decoders), which is all :class:`LaGSMultiViewSineEmbedding` and :class:`LaGSPETRPositionEmbedding3D`
change besides their constructor arguments.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from mmdet.models.layers import inverse_sigmoid
from mmdet3d.registry import MODELS
from mmengine.model import BaseModule
from torch import Tensor, nn

from ...structures import GridSpec

#: Spacings of the depth bins along a camera ray that :func:`ray_depths` understands.
DEPTH_SCALINGS = ('linear', 'quadratic')


# --------------------------------------------------------------------------- fixed features
def sine_waves(x: Tensor, num_feats: int, temperature: float, interleave: bool) -> Tensor:
    """Sine / cosine channels of already scaled positions.

    Args:
        x: (...) positions (e.g. a [0, 1] coordinate times 2 pi), in the dtype to compute in.
        num_feats: F channels (even).
        temperature: wavelength base: channel ``i`` divides ``x`` by ``temperature ** (2 (i // 2) / F)``.
        interleave: channel layout: True ``[sin_0, cos_1, sin_2, cos_3, ...]`` (the query encodings),
            False ``[sin_0, sin_2, ..., cos_1, cos_3, ...]`` (the image-grid encoding).

    Returns:
        (..., F) in the dtype of ``x``.
    """
    if num_feats % 2:
        raise ValueError(f'sine features: num_feats must be even, got {num_feats}')
    index = torch.arange(num_feats, dtype=x.dtype, device=x.device)
    divisor = temperature ** (2 * torch.div(index, 2, rounding_mode='floor') / num_feats)
    phases = x.unsqueeze(-1) / divisor
    sines, cosines = phases[..., 0::2].sin(), phases[..., 1::2].cos()
    if interleave:
        return torch.stack((sines, cosines), dim=-1).flatten(-2)
    return torch.cat((sines, cosines), dim=-1)


def sine_encoding(
    points01: Tensor,
    num_feats: int = 128,
    temperature: float = 10000.0,
    axis_order: Sequence[int] | None = None,
    *,
    scale: float = 2 * math.pi,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Sine / cosine encoding of each coordinate (any number of axes; mmdet's
    ``coordinate_to_encoding`` handles only 2 or 4).

    Args:
        points01: (..., D) coordinates normalised to [0, 1].
        num_feats: F channels per axis (even).
        temperature: wavelength base of the frequencies.
        axis_order: order in which the axes' encodings are concatenated (None: as given; the released
            LaGS model encodes (x, y, z) points as (y, x, z): ``(1, 0, 2)``).
        scale: factor applied to the coordinates (2 pi: a [0, 1] coordinate spans one period of the
            fastest channel pair).
        dtype: compute dtype (None: ``points01``'s, promoted to at least float32).

    Returns:
        (..., D * F): per axis, interleaved ``sin / cos`` of ``x * scale / temperature ** (2 k / F)``
        (:func:`sine_waves` with ``interleave=True``).
    """
    if axis_order is not None:
        points01 = points01[..., list(axis_order)]
    dtype = dtype or torch.promote_types(points01.dtype, torch.float32)
    return sine_waves(points01.to(dtype) * scale, num_feats, temperature, interleave=True).flatten(-2)


def fourier_features(coords01: Tensor, num_frequencies: int) -> Tensor:
    """Sinusoidal octave features of normalised coordinates.

    For every axis a and frequency index k in [0, num_frequencies) the features are
    ``sin(2 pi 2**k x_a)`` and ``cos(2 pi 2**k x_a)``, laid out as ``[sin (3 * F), cos (3 * F)]``
    with the axis varying fastest inside each frequency block.

    Args:
        coords01 (Tensor): (..., 3) coordinates normalised to [0, 1] over the grid range.
        num_frequencies (int): F, the number of octaves.

    Returns:
        Tensor: (..., 6 * F) features.
    """
    freqs = 2.0 ** torch.arange(num_frequencies, dtype=coords01.dtype, device=coords01.device)
    # (..., F, 3): frequency-major so a block of 3 holds one octave of x, y, z.
    angles = 2.0 * math.pi * coords01.unsqueeze(-2) * freqs.unsqueeze(-1)
    angles = angles.flatten(-2)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def image_padding_mask(
    feat_hw: Sequence[int], img_hw: Sequence[int], padding_lrtb: Sequence[int], device=None
) -> Tensor:
    """(h, w) bool mask, True where the feature cell lies in the image's padding.

    The pixel mask (1 in the padding ``left, right, top, bottom`` of an ``img_hw`` image) is resized
    to the feature grid by nearest-neighbour interpolation.
    """
    img_h, img_w = (int(v) for v in img_hw)
    left, right, top, bottom = (int(v) for v in padding_lrtb)
    mask = torch.ones((1, 1, img_h, img_w), dtype=torch.uint8, device=device)
    mask[..., top : img_h - bottom, left : img_w - right] = 0
    return F.interpolate(mask, size=tuple(int(v) for v in feat_hw), mode='nearest')[0, 0].bool()


def multiview_sine_features(
    padding_mask: Tensor,
    num_feats: int,
    temperature: float = 10000.0,
    *,
    normalize: bool = True,
    scale: float = 2 * math.pi,
    eps: float = 1e-6,
    dtype: torch.dtype = torch.float32,
    op: str = 'multiview_sine_features',
) -> Tensor:
    """Sine features of the multi-camera feature grid from its padding mask.

    The valid (unpadded) cells are counted cumulatively along the cameras, the rows and the columns;
    with ``normalize`` each count is divided by its last value (+ ``eps``) and multiplied by ``scale``.
    Per axis :func:`sine_waves` (block layout: sines of the even channels, then cosines of the odd
    ones); the axes are concatenated as (camera, row, column).

    Args:
        padding_mask: (B, N, h, w) bool, True on padded cells.
        num_feats: F channels per axis (even).
        temperature: wavelength base.
        normalize: normalise the counts to (0, scale].
        scale: range of the normalised counts.
        eps: added to the last count before the division.
        dtype: compute dtype.
        op: name that prefixes the error message.

    Returns:
        (B, N, 3 F, h, w) in ``dtype``.
    """
    if padding_mask.dim() != 4:
        raise ValueError(f'{op}: padding_mask must be (B, N, h, w), got {tuple(padding_mask.shape)}')
    valid = (~padding_mask.bool()).to(dtype)
    blocks = []
    for dim in (1, 2, 3):  # camera, row, column
        count = valid.cumsum(dim)
        if normalize:
            last = count.narrow(dim, count.shape[dim] - 1, 1)
            count = count / (last + eps) * scale
        blocks.append(sine_waves(count, num_feats, temperature, interleave=False))
    return torch.cat(blocks, dim=-1).permute(0, 1, 4, 2, 3)


def ray_depths(
    depth_bins: int,
    depth_range: Sequence[float],
    scaling: str = 'quadratic',
    dtype: torch.dtype = torch.float32,
    device=None,
) -> Tensor:
    """(D,) depths in metres of the bins along a camera ray: bin ``k`` of ``D`` lies at
    ``d0 + k (d1 - d0) / D`` ('linear') or ``d0 + (d1 - d0) k (k + 1) / (D (D + 1))`` ('quadratic', the
    linear-increasing discretisation of PETR), ``(d0, d1) = depth_range``."""
    if scaling not in DEPTH_SCALINGS:
        raise ValueError(f'ray depths: scaling must be one of {DEPTH_SCALINGS}, got {scaling!r}')
    k = torch.arange(depth_bins, dtype=dtype, device=device)
    near, far = (float(v) for v in depth_range)
    if scaling == 'linear':
        return near + k * (far - near) / depth_bins
    return near + (far - near) * k * (k + 1) / (depth_bins * (depth_bins + 1))


def ray_points(
    img2ego: Tensor,
    feat_hw: Sequence[int],
    img_hw: Sequence[int],
    depths: Tensor,
    pixel_offset: float = 0.0,
    depth_eps: float = 0.0,
) -> Tensor:
    """The frustum of every feature cell: points at ``depths`` along the ray through the cell.

    Cell (i, j) of an h x w map over an H x W image looks along pixel
    ``u = (j + pixel_offset) * W / w``, ``v = (i + pixel_offset) * H / h``; the point at depth ``d`` is
    ``img2ego @ [u d', v d', d, 1]`` with ``d' = max(d, depth_eps)``.

    Args:
        img2ego: (B, N, 4, 4) maps image pixels ``[u d, v d, d, 1]`` to ego (LiDAR) metres; its dtype is
            the compute dtype.
        feat_hw: (h, w) of the feature map.
        img_hw: (H, W) pixels of the (padded) image the feature map covers.
        depths: (D,) bin depths, metres.
        pixel_offset: position inside the cell that is lifted, in cells (0: the corner, 0.5: the centre).
        depth_eps: lower clamp of the depth that multiplies (u, v).

    Returns:
        (B, N, h, w, D, 3) ego points, metres.
    """
    h, w = (int(v) for v in feat_hw)
    img_h, img_w = (float(v) for v in img_hw)
    dtype, device = img2ego.dtype, img2ego.device
    v = (torch.arange(h, dtype=dtype, device=device) + pixel_offset) * (img_h / h)
    u = (torch.arange(w, dtype=dtype, device=device) + pixel_offset) * (img_w / w)
    vv, uu, dd = torch.meshgrid(v, u, depths.to(dtype), indexing='ij')  # (h, w, D)
    dm = dd.clamp(min=depth_eps)
    pix = torch.stack((uu * dm, vv * dm, dd, torch.ones_like(dd)), dim=-1)  # (h, w, D, 4)
    return torch.einsum('bnij,hwdj->bnhwdi', img2ego, pix)[..., :3]


def conv_mlp(in_dims: int, hidden_dims: int, out_dims: int) -> nn.Sequential:
    """1x1 conv - ReLU - 1x1 conv (state-dict keys ``0.*`` and ``2.*``)."""
    return nn.Sequential(
        nn.Conv2d(in_dims, hidden_dims, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden_dims, out_dims, 1)
    )


def linear_mlp(in_dims: int, hidden_dims: int, out_dims: int) -> nn.Sequential:
    """Linear - ReLU - Linear (state-dict keys ``0.*`` and ``2.*``)."""
    return nn.Sequential(
        nn.Linear(in_dims, hidden_dims), nn.ReLU(inplace=True), nn.Linear(hidden_dims, out_dims)
    )


# --------------------------------------------------------------------------- point encodings
@MODELS.register_module()
class LaGSKeypointSineEncoding(BaseModule):
    """(B, P, 3) keypoints in [0, 1] -> (B, P, C) position embedding.

    :func:`sine_encoding` (``3 * num_feats`` channels, axes in ``axis_order``, computed in the dtype of
    the keypoints), then Linear - ReLU - Linear to ``embed_dims`` (released: 128 features per axis,
    axes (y, x, z), 384 -> 256 -> 256).

    Args:
        embed_dims (int): C.
        num_feats (int): sine features per axis (even).
        temperature (float): frequency base of the sine features.
        axis_order (Sequence[int]): order of the (x, y, z) axes' blocks (released: (1, 0, 2)).
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_feats: int = 128,
        temperature: float = 10000.0,
        axis_order: Sequence[int] = (1, 0, 2),
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_feats % 2:
            raise ValueError(f'LaGSKeypointSineEncoding: num_feats must be even, got {num_feats}')
        if sorted(axis_order) != [0, 1, 2]:
            raise ValueError(f'LaGSKeypointSineEncoding: axis_order must order (0, 1, 2), got {axis_order}')
        self.num_feats = num_feats
        self.temperature = temperature
        self.axis_order = tuple(int(a) for a in axis_order)
        self.mlp = linear_mlp(3 * num_feats, embed_dims, embed_dims)

    def features(self, coords01: Tensor) -> Tensor:
        """(..., 3) keypoints in [0, 1] (x, y, z) -> (..., 3 * num_feats) sine features."""
        if coords01.shape[-1] != 3:
            raise ValueError(
                f'LaGSKeypointSineEncoding: coords must be (..., 3), got {tuple(coords01.shape)}'
            )
        return sine_encoding(
            coords01, self.num_feats, self.temperature, self.axis_order, dtype=coords01.dtype
        )

    def forward(self, coords01: Tensor) -> Tensor:
        """coords01 (B, P, 3) in [0, 1] (x, y, z) -> (B, P, C)."""
        return self.mlp(self.features(coords01).to(self.mlp[0].weight.dtype))


@MODELS.register_module()
class LaGSFourierPositionalEncoding(BaseModule):
    """Fourier features of metric coordinates followed by a 2-layer MLP to ``embed_dims``.

    The encoder adds the result to queries and keys (never values) of every attention, so relations
    between points are learned from their positions instead of fixed neighbourhoods.

    Args:
        embed_dims (int): C, output channels.
        num_frequencies (int): F octaves per axis; 8 reaches a period of 80 m / 2**7 = 0.625 m in x.
        grid (GridSpec | Mapping): the voxel grid (``GridSpec`` or its config dict); coordinates
            are normalised to [0, 1] over its range.
    """

    def __init__(
        self,
        grid: GridSpec | Mapping,
        embed_dims: int = 256,
        num_frequencies: int = 8,
        init_cfg: dict | None = None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_frequencies < 1:
            raise ValueError(f'num_frequencies must be >= 1, got {num_frequencies}')
        self.grid = GridSpec.coerce(grid)
        self.num_frequencies = num_frequencies
        self.mlp = linear_mlp(6 * num_frequencies, embed_dims, embed_dims)

    def normalise(self, coords: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) in [0, 1] over the grid range (not clamped).

        The range is taken in float32 and then cast to ``coords``' dtype (not computed in that
        dtype), so a float64 or bf16 input sees the same corner and extent as the float32 model.
        """
        lo = self.grid.min_tensor(coords.device, torch.float32).to(coords)
        return (coords - lo) / self.grid.size_tensor(coords.device, torch.float32).to(coords)

    def forward(self, coords: Tensor) -> Tensor:
        """Encode coordinates.

        Args:
            coords (Tensor): (B, P, 3) metres in the ego frame.

        Returns:
            Tensor: (B, P, C) positional embedding.
        """
        if coords.shape[-1] != 3:
            raise ValueError(f'coords must end in 3 (x, y, z), got shape {tuple(coords.shape)}')
        feats = fourier_features(self.normalise(coords), self.num_frequencies)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))


# --------------------------------------------------------------------------- image-token encodings
class _KeyedMLP:
    """Mixin: the encoding's MLP lives under the state-dict key ``mlp_key`` (the key layout of the
    released checkpoint's converted weights at the place the encoding is used)."""

    mlp_key = 'mlp'

    def projection(self) -> nn.Sequential:
        """The 1x1-conv MLP (stored as ``self.<mlp_key>``)."""
        return self.get_submodule(self.mlp_key)

    def project(self, feats: Tensor) -> Tensor:
        """(B, N, K, h, w) features -> (B, N, C, h, w) through the MLP, in its weight dtype."""
        mlp = self.projection()
        bsz, cams = feats.shape[:2]
        out = mlp(feats.flatten(0, 1).to(mlp[0].weight.dtype))
        return out.view(bsz, cams, *out.shape[1:])


@MODELS.register_module()
class LaGSMultiViewSineEncoding(_KeyedMLP, BaseModule):
    """Padding mask (B, N, h, w) -> position embedding (B, N, C, h, w): :func:`multiview_sine_features`
    (``3 * num_feats`` channels), then 1x1 conv - ReLU - 1x1 conv (released: 384 -> 1024 -> 256); the
    encoder transformer's instance (MLP keys ``mlp.{0,2}``).

    Args:
        embed_dims (int): C.
        num_feats (int): features per axis (even).
        hidden_dims (int, optional): width of the MLP (None: ``4 * embed_dims``).
        temperature (float): frequency base.
        normalize (bool): normalise the counts to (0, scale].
        scale (float): range of the normalised counts.
        eps (float): added to the last count before the division.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_feats: int = 128,
        hidden_dims: int | None = None,
        temperature: float = 10000.0,
        normalize: bool = True,
        scale: float = 2 * math.pi,
        eps: float = 1e-6,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        if num_feats % 2:
            raise ValueError(f'{type(self).__name__}: num_feats must be even, got {num_feats}')
        self.embed_dims = embed_dims
        self.num_feats = num_feats
        self.temperature = temperature
        self.normalize = normalize
        self.scale = scale
        self.eps = eps
        hidden_dims = 4 * embed_dims if hidden_dims is None else hidden_dims
        self.add_module(self.mlp_key, conv_mlp(3 * num_feats, hidden_dims, embed_dims))

    def sine_features(self, padding_mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """(B, N, h, w) bool -> (B, N, 3 * num_feats, h, w) raw sine features."""
        return multiview_sine_features(
            padding_mask,
            self.num_feats,
            self.temperature,
            normalize=self.normalize,
            scale=self.scale,
            eps=self.eps,
            dtype=dtype,
            op=type(self).__name__,
        )

    def forward(self, padding_mask: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        """padding_mask (B, N, h, w) bool (True = padding) -> (B, N, C, h, w); the features are
        computed in ``dtype`` (None: the MLP's weight dtype)."""
        dtype = dtype or self.projection()[0].weight.dtype
        return self.project(self.sine_features(padding_mask, dtype))


@MODELS.register_module()
class LaGSMultiViewSineEmbedding(LaGSMultiViewSineEncoding):
    """:class:`LaGSMultiViewSineEncoding` as the tracking head holds it: the MLP (``num_feats * 3 ->
    4 C -> C`` by default) is stored as ``encoder.{0,2}``. Arguments as :class:`LaGSMultiViewSineEncoding`.
    """

    mlp_key = 'encoder'


class CameraRayEncoding(_KeyedMLP, BaseModule):
    """The PETR-style ray embedding shared by :class:`LaGSPerspectiveRayEncoding` and
    :class:`LaGSPETRPositionEmbedding3D` (not registered: they only choose its arguments, the MLP's
    key and the call signature).

    :func:`ray_points` at the :func:`ray_depths` bins, normalised to [0, 1] by ``position_range``
    (optionally clamped to ``[sigmoid_eps, 1 - sigmoid_eps]``), channels depth-major (``3 k + axis``),
    ``inverse_sigmoid`` and an MLP of 1x1 convs (released: 64 quadratic bins, 192 -> 1024 -> 256).

    Args:
        embed_dims (int): C.
        depth_bins (int): D.
        depth_range (Sequence[float]): (d0, d1) metres.
        position_range (Sequence[float]): (x_min, y_min, z_min, x_max, y_max, z_max) metres.
        scaling (str): 'linear' or 'quadratic' depth spacing.
        hidden_dims (int): width of the MLP.
        depth_eps (float): lower clamp of the depth multiplying (u, v).
        sigmoid_eps (float): ``inverse_sigmoid`` clamp.
        pixel_offset (float): lifted position inside a cell, in cells (0: its corner; 0.5: its centre).
        clamp_normalised (bool): clamp the normalised points before ``inverse_sigmoid``.
    """

    def __init__(
        self,
        embed_dims: int = 256,
        depth_bins: int = 64,
        depth_range: Sequence[float] = (1.0, 45.0),
        position_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        scaling: str = 'quadratic',
        hidden_dims: int = 1024,
        depth_eps: float = 1e-5,
        sigmoid_eps: float = 1e-5,
        pixel_offset: float = 0.0,
        clamp_normalised: bool = False,
        init_cfg=None,
    ) -> None:
        super().__init__(init_cfg=init_cfg)
        name = type(self).__name__
        if scaling not in DEPTH_SCALINGS:
            raise ValueError(f'{name}: scaling must be one of {DEPTH_SCALINGS}, got {scaling!r}')
        if len(position_range) != 6 or len(depth_range) != 2:
            raise ValueError(
                f'{name}: position_range needs 6 values (min xyz, max xyz) and depth_range 2, got '
                f'{tuple(position_range)} and {tuple(depth_range)}'
            )
        self.embed_dims = embed_dims
        self.depth_bins = depth_bins
        self.depth_range = tuple(float(v) for v in depth_range)
        self.position_range = tuple(float(v) for v in position_range)
        self.scaling = scaling
        self.depth_eps = depth_eps
        self.sigmoid_eps = sigmoid_eps
        self.pixel_offset = pixel_offset
        self.clamp_normalised = clamp_normalised
        self.add_module(self.mlp_key, conv_mlp(3 * depth_bins, hidden_dims, embed_dims))

    def bin_depths(self, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
        """(D,) bin depths, metres."""
        return ray_depths(self.depth_bins, self.depth_range, self.scaling, dtype, device)

    def check_matrix(self, name: str, matrix: Tensor) -> None:
        """Raises when ``matrix`` is not (B, N, 4, 4) (the message names ``name``)."""
        if matrix.dim() != 4 or matrix.shape[-2:] != (4, 4):
            raise ValueError(f'{type(self).__name__}: {name} must be (B, N, 4, 4), got {tuple(matrix.shape)}')

    def points(self, img2ego: Tensor, feat_hw: Sequence[int], img_hw: Sequence[int]) -> Tensor:
        """(B, N, 4, 4) -> (B, N, h, w, D, 3) ego points (metres) along every cell's ray, in the
        dtype of ``img2ego``."""
        depths = self.bin_depths(img2ego.dtype, img2ego.device)
        return ray_points(img2ego, feat_hw, img_hw, depths, self.pixel_offset, self.depth_eps)

    def normalised(self, points: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) over ``position_range`` ([0, 1] inside; clamped with
        ``clamp_normalised``). The range is taken from the configured floats in ``points``' dtype."""
        lo = points.new_tensor(self.position_range[:3])
        pts01 = (points - lo) / (points.new_tensor(self.position_range[3:]) - lo)
        if self.clamp_normalised:
            pts01 = pts01.clamp(self.sigmoid_eps, 1.0 - self.sigmoid_eps)
        return pts01

    def embed(self, img2ego: Tensor, feat_hw: Sequence[int], img_hw: Sequence[int]) -> Tensor:
        """img2ego (B, N, 4, 4) (pixels ``[u d, v d, d, 1]`` -> ego metres; geometry in its dtype),
        feature (h, w), image (H, W) pixels -> (B, N, C, h, w) in the MLP's dtype."""
        pts01 = self.normalised(self.points(img2ego, feat_hw, img_hw))
        coords = inverse_sigmoid(pts01, self.sigmoid_eps).flatten(-2)  # (B, N, h, w, 3 D), depth-major
        return self.project(coords.permute(0, 1, 4, 2, 3))


@MODELS.register_module()
class LaGSPerspectiveRayEncoding(CameraRayEncoding):
    """(B, N, 4, 4) image -> ego transforms -> (B, N, C, h, w) ray position embedding: the encoder
    transformer's :class:`CameraRayEncoding` (MLP keys ``mlp.{0,2}``; cells lifted at their corner,
    no clamp before ``inverse_sigmoid``). Arguments as :class:`CameraRayEncoding`."""

    def forward(self, img2ego: Tensor, feat_hw: Sequence[int], img_hw: Sequence[int]) -> Tensor:
        """img2ego (B, N, 4, 4) (pixels ``[u d, v d, d, 1]`` -> ego metres), feature (h, w), image
        (H, W) pixels -> (B, N, C, h, w)."""
        self.check_matrix('img2ego', img2ego)
        return self.embed(img2ego, feat_hw, img_hw)


@MODELS.register_module()
class LaGSPETRPositionEmbedding3D(CameraRayEncoding):
    """3D position embedding of image features from camera geometry (the decoders'
    :class:`CameraRayEncoding`, called with ``lidar2img``).

    Every feature pixel is lifted to a frustum of ``depth_num`` points (linear-increasing depth bins, as
    in PETR), mapped into the ego/LiDAR frame with the inverse of ``lidar2img``, normalised over
    ``position_range``, and embedded by a 1x1-conv MLP ``3 D -> 4 C -> C`` stored as ``encoder.{0,2}``,
    so that image keys carry 3D geometry that the queries' 3D positional embeddings can match. The
    geometry runs in at least float32 (a bf16 4x4 camera inverse is unusable).

    Args:
        embed_dims: output channels C.
        depth_num: depth bins per pixel (PETR: 64).
        depth_start: nearest bin depth in metres.
        depth_max: end of the bin range in metres (the lifting range of the paper, [1, 45] m); bin i
            lies at ``depth_start + (depth_max - depth_start) * i * (i + 1) / (D * (D + 1))``.
        position_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres over which the lifted points
            are normalised to [0, 1]; points outside are clamped to the border before the MLP.
        eps: clamp margin of the normalised coordinates for the inverse sigmoid.
        pixel_offset: feature-cell position in cells that is lifted (0.5: the cell centre; the released
            LaGS model: 0.0, the cell's top-left corner).
        clamp_normalised: clamp the normalised points to [eps, 1 - eps] before the inverse sigmoid (the
            released model does not; its inverse sigmoid alone clamps numerator and denominator).
    """

    mlp_key = 'encoder'

    def __init__(
        self,
        embed_dims: int = 256,
        depth_num: int = 64,
        depth_start: float = 1.0,
        depth_max: float = 45.0,
        position_range: Sequence[float] = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4),
        eps: float = 1e-5,
        pixel_offset: float = 0.5,
        clamp_normalised: bool = True,
        init_cfg: dict | None = None,
    ) -> None:
        if not 0 < depth_start < depth_max:
            raise ValueError(f'need 0 < depth_start ({depth_start}) < depth_max ({depth_max})')
        super().__init__(
            embed_dims=embed_dims,
            depth_bins=depth_num,
            depth_range=(depth_start, depth_max),
            position_range=position_range,
            scaling='quadratic',
            hidden_dims=4 * embed_dims,
            depth_eps=0.0,  # depths start above 0: the rays' (u, v) are scaled unclamped
            sigmoid_eps=eps,
            pixel_offset=pixel_offset,
            clamp_normalised=clamp_normalised,
            init_cfg=init_cfg,
        )

    @staticmethod
    def _img2lidar(lidar2img: Tensor, img2lidar: Tensor | None) -> Tensor:
        """The inverse camera matrix in at least float32 (computed when not given)."""
        dtype = torch.promote_types(lidar2img.dtype, torch.float32)
        if img2lidar is None:
            img2lidar = torch.linalg.inv(lidar2img.to(dtype))
        return img2lidar.to(dtype)

    def forward(
        self,
        feat_hw: tuple[int, int],
        lidar2img: Tensor,
        img_shape: tuple[int, int],
        img2lidar: Tensor | None = None,
    ) -> Tensor:
        """Embeds the frustum of every feature pixel -> (B, N, C, H, W) position embedding.

        Args:
            feat_hw: (H, W) of the feature map.
            lidar2img: (B, N, 4, 4) of the augmented images: homogeneous ego points -> (u*d, v*d, d, 1)
                image pixels.
            img_shape: (H_img, W_img) padded image size in pixels that the feature map covers.
            img2lidar: optional (B, N, 4, 4) inverse of ``lidar2img`` (computed when not given).
        """
        self.check_matrix('lidar2img', lidar2img)
        return self.embed(self._img2lidar(lidar2img, img2lidar), feat_hw, img_shape)
