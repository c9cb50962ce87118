"""Frustum geometry of the explicit (LSS) lifting: where each (camera, depth bin, feature cell) lies.

The released LaGS lifts with one matrix per camera, ``image_to_ego`` (here ``img2grid``, ``(B, N, 4,
4)``): it maps the augmented-image homogeneous point ``[u d, v d, d, 1]`` (pixels, camera-``z``
depth ``d`` in metres) to the grid frame. The data pipeline builds it in float64 as
``inv(K' @ grid2cam)`` with ``K' = img_aug_mat @ cam2img`` and ``grid2cam = lidar2cam @
inv(lidar2grid)`` (each camera through its own ego pose at its own timestamp, as the infos'
``lidar2cam`` is; ``LaGSGridFrame`` writes it), and the model rounds it to float32 once.
:func:`image_to_frame` composes the same matrix from its factors for callers without that key.

Pixel convention (the release's, ``LaGSImageAug(intrinsics_convention='corner')``): pixel
coordinates are continuous, an image of width ``W`` spans ``u`` in ``[0, W]`` and pixel ``i`` covers
``[i, i + 1)``. A resize by ``s`` is ``u -> s * u``, a crop at ``x0`` is ``u -> u - x0`` and a
horizontal flip of a width-``W`` image is ``u -> W - u``. Feature cell ``(r, c)`` of a stride-``S``
map is lifted along the ray through ``(c S, r S)``, the **top-left corner** of the pixels it pools
(``cell_offset=0``, the release: ``u = j * img_w / w``), or optionally through their centre
``((c + 0.5) S, (r + 0.5) S)`` (``cell_offset=0.5``).

``img_aug_matrix`` (``(B, N, 4, 4)`` or ``(B, N, 3, 3)``) is the data pipeline's ``img_aug_mat``: it
maps original-image pixels to augmented ones in **depth-scaled** homogeneous form, ``[u' d, v' d, d,
1]^T = A [u d, v d, d, 1]^T``, i.e. the pixel affine's translation sits in ``A[:2, 2]`` and the
augmented intrinsics are ``K' = A @ K`` (``lidar2img = img_aug_mat @ cam2img @ lidar2cam``). A 3x3
is the top-left block. (mmdet3d's ``ImageAug3D`` form, translation in ``A[:2, 3]`` acting on ``[u,
v, d, 1]``, is refused: it would silently drop a crop.)
"""

import torch
from torch import Tensor


def as_matrix4(name: str, matrix: Tensor, batch_shape: tuple[int, ...]) -> Tensor:
    """Check ``matrix`` is ``batch_shape + (3, 3)`` or ``batch_shape + (4, 4)``; return it as 4x4
    float64. A 3x3 becomes the top-left block (intrinsics, depth-scaled pixel maps).

    Raises ``ValueError`` naming ``name`` and the shape at fault.
    """
    if not isinstance(matrix, Tensor):
        matrix = torch.as_tensor(matrix)
    shape = tuple(matrix.shape)
    if shape[:-2] != tuple(batch_shape) or shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(f'{name} must have shape {tuple(batch_shape)} + (3, 3) or (4, 4), got {shape}')
    matrix = matrix.to(torch.float64)
    if shape[-1] == 4:
        return matrix
    out = torch.eye(4, dtype=torch.float64, device=matrix.device).expand(*batch_shape, 4, 4).clone()
    out[..., :3, :3] = matrix
    return out


def augmented_intrinsics(
    cam2img: Tensor, img_aug_matrix: Tensor | None, batch_shape: tuple[int, ...]
) -> Tensor:
    """``K' = img_aug_matrix @ cam2img``, float64 ``batch_shape + (4, 4)`` (see the module docstring).

    Raises ``ValueError`` for a matrix of the wrong shape or an ``img_aug_matrix`` that is not a
    depth-scaled 2D pixel affine (depth row ``[0, 0, 1, 0]``, last row ``[0, 0, 0, 1]``, ``A[:2, 3] =
    0``).
    """
    intrinsics = as_matrix4('cam2img', torch.as_tensor(cam2img), batch_shape)
    if img_aug_matrix is None:
        return intrinsics
    aug = as_matrix4('img_aug_matrix', torch.as_tensor(img_aug_matrix).to(intrinsics.device), batch_shape)
    rows = torch.tensor([[0.0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64, device=aug.device)
    if not torch.allclose(aug[..., 2:, :], rows.expand_as(aug[..., 2:, :])):
        raise ValueError(
            'img_aug_matrix rows 2-3 must be [0, 0, 1, 0] and [0, 0, 0, 1] '
            '(a 2D pixel affine that keeps depth)'
        )
    if bool(aug[..., :2, 3].abs().gt(0).any()):
        raise ValueError(
            'img_aug_matrix[:2, 3] must be 0: the matrix acts on depth-scaled pixels [u d, v d, d, 1] '
            "with the translation in column 2, as LaGSImageAug writes img_aug_mat (mmdet3d's ImageAug3D "
            'form puts it in column 3)'
        )
    return aug @ intrinsics


def camera_matrices(
    cam2img: Tensor, cam2frame: Tensor, img_aug_matrix: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The checked float64 ``(B, N, 4, 4)`` extrinsic ``cam2frame`` and augmented intrinsic
    ``img_aug @ cam2img`` (arguments as :func:`image_to_frame`), on the device of ``cam2frame``.

    Raises:
        ValueError: a matrix of the wrong shape, or an ``img_aug_matrix`` that changes depth.
    """
    cam2frame = torch.as_tensor(cam2frame)
    if cam2frame.dim() != 4:
        raise ValueError(f'cam2frame must have shape (B, N, 4, 4), got {tuple(cam2frame.shape)}')
    batch_shape = tuple(cam2frame.shape[:2])
    extrinsic = as_matrix4('cam2frame', cam2frame, batch_shape)
    intrinsic = augmented_intrinsics(
        torch.as_tensor(cam2img).to(cam2frame.device), img_aug_matrix, batch_shape
    )
    return extrinsic, intrinsic


def image_to_frame(
    cam2img: Tensor,
    cam2frame: Tensor,
    img_aug_matrix: Tensor | None = None,
    frame_aug_matrix: Tensor | None = None,
) -> Tensor:
    """``img2frame = frame_aug @ cam2frame @ inv(img_aug @ cam2img)``, float64 ``(B, N, 4, 4)``.

    Args:
        cam2img: ``(B, N, 3, 3)`` / ``(B, N, 4, 4)`` intrinsics of the original images (pixels).
        cam2frame: ``(B, N, 4, 4)`` camera -> output frame (metres), e.g. ``inv(grid2cam)``.
        img_aug_matrix: ``(B, N, 4, 4)`` / ``(B, N, 3, 3)`` original -> augmented pixels, depth-scaled
            (see the module docstring); ``None`` means no image augmentation.
        frame_aug_matrix: ``(B, 4, 4)`` output frame -> augmented output frame (a BEV / 3D
            augmentation such as mmdet3d's ``lidar_aug_matrix``); ``None`` means identity.

    Returns:
        the matrix taking the augmented image's ``[u d, v d, d, 1]`` to the (augmented) output frame.

    Raises:
        ValueError: a matrix of the wrong shape, or an ``img_aug_matrix`` that changes depth.
    """
    cam2frame, intrinsics = camera_matrices(cam2img, cam2frame, img_aug_matrix)
    batch_shape, device = tuple(cam2frame.shape[:2]), cam2frame.device
    out = cam2frame @ torch.linalg.inv(intrinsics)
    if frame_aug_matrix is not None:
        frame_aug = as_matrix4(
            'frame_aug_matrix', torch.as_tensor(frame_aug_matrix).to(device), batch_shape[:1]
        )
        out = frame_aug[:, None] @ out
    return out


def lss_frustum_points(
    img2frame: Tensor,
    depths: Tensor,
    feat_size: tuple[int, int],
    downsample: int,
    cell_offset: float = 0.0,
) -> Tensor:
    """3D position of every lifted pseudo point, float32 metres of the output (grid) frame.

    As released, everything runs in float32 whatever the dtype of the inputs: the pixel grid
    ``u = (c + cell_offset) * downsample``, ``v = (r + cell_offset) * downsample``, the frustum
    ``[u d, v d, d, 1]`` and its product with ``img2frame`` rounded to float32 (a float64 matrix from
    the data pipeline is rounded once, as the release's ``image_to_ego`` is).

    Args:
        img2frame: ``(B, N, 4, 4)`` augmented-image ``[u d, v d, d, 1]`` -> output frame (the
            pipeline's ``img2grid``, or :func:`image_to_frame`).
        depths: ``(D,)`` camera-``z`` depth of every bin's pseudo point, metres (all > 0).
        feat_size: ``(h, w)`` of the feature map.
        downsample: stride of the feature map in augmented-image pixels.
        cell_offset: where in its ``downsample x downsample`` pixel block a cell's ray passes, in
            cells: 0 (the block's top-left corner, the release) or 0.5 (its centre).

    Returns:
        float32 ``(B, N, D, h, w, 3)``: point of bin ``k`` of cell ``(r, c)`` of camera ``n``.
    """
    img2frame = torch.as_tensor(img2frame)
    if img2frame.dim() != 4 or tuple(img2frame.shape[-2:]) != (4, 4):
        raise ValueError(f'img2frame must have shape (B, N, 4, 4), got {tuple(img2frame.shape)}')
    device = img2frame.device
    depths = torch.as_tensor(depths).to(device=device, dtype=torch.float32)
    if depths.dim() != 1 or not bool((depths > 0).all()):
        raise ValueError('depths must be a 1D tensor of positive depths (metres)')
    h, w = feat_size
    f32 = dict(dtype=torch.float32, device=device)
    u = (torch.arange(w, **f32) + cell_offset) * downsample
    v = (torch.arange(h, **f32) + cell_offset) * downsample
    d = depths.view(-1, 1, 1).expand(-1, h, w)
    frustum = torch.stack(
        [u.view(1, 1, w) * d, v.view(1, h, 1) * d, d, torch.ones_like(d)], dim=-1
    )  # (D, h, w, 4)
    matrix = img2frame[..., :3, :].to(torch.float32)
    return torch.einsum('bnij,dhwj->bndhwi', matrix, frustum)
