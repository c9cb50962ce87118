"""Whole-model conversion of a released LaGS checkpoint (Lightning) into an mmengine checkpoint.

The released files (``lags_2s-<v99|r50>-<nusc|waymo>-<f1|f3>.ckpt``) are Lightning checkpoints: the
EMA-averaged weights under ``state_dict`` with no key prefix (LightningModule attribute paths such as
``depth_net.reduce_conv.0.weight``), the raw weights under ``current_model_state``. :data:`BLOCKS`
says, for every block of the released model, which released key prefixes it owns, where the block sits
in our :class:`~lags.models.detectors.LaGS` and which per-block mapping converts its keys; every
released key must be consumed by exactly one block and every key of our model produced by one.
The released SGE checkpoints (``sge-<v99|r50>-<nusc|waymo>-<f1p7|f3p5>.ckpt``, the streaming successor
in the same repository, docs/sge.md) use :data:`SGE_BLOCKS`: no coarse Gaussian decoders, plus the
ego-motion compensation; :func:`detect_family` tells the two apart.

Used by ``tools/convert_official_checkpoint.py`` and ``tools/analysis/count_params.py --official``.
"""

from __future__ import annotations

import hashlib
import os
import os.path as osp
import tempfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..engine.checkpoint import checkpoint_fit
from . import adapters
from .common import ReleasedKeyError
from .tracking_head import TOP_LEVEL_PREFIXES
from .voxel_transformer import ENCODER_PREFIXES

#: Where the weights of a released checkpoint live (``--raw``: the non-averaged ones).
EMA_STATE_KEY = 'state_dict'
RAW_STATE_KEY = 'current_model_state'
#: Top-level keys only a Lightning checkpoint has (any one of them identifies it).
LIGHTNING_MARKERS = ('pytorch-lightning_version', 'current_model_state', 'averaging_state', 'loops')
#: Released keys that tell the released variants apart.
V99_MARKER = 'img_backbone.stem.0.conv.weight'
R50_MARKER = 'img_backbone.conv1.weight'
REFINER_PREFIX = 'st_reasoner.'
#: Released key whose first dimension is the number of occupancy classes (nuScenes 18, Waymo 16).
OCC_CLASSES_KEY = 'voxel_predictor.2.weight'
DATASET_BY_OCC_CLASSES = {18: 'nuscenes', 16: 'waymo'}
#: SGE (the streaming successor, released in the same repository): its feature-aware ego-motion
#: compensation, and the coarse Gaussian decoders it removes (LaGS has them).
SGE_MARKER = 'ego_motion_compensation.update_gate'
EMC_PREFIX = 'ego_motion_compensation.'
COARSE_DECODER_PREFIX = 'cls_decoder_gauss.coarse.'
FINE_DECODER_PREFIX = 'cls_decoder_gauss.fine.'
FAMILIES = ('lags', 'sge')
#: How messages name them, with their article.
FAMILY_NAMES = {'lags': 'a LaGS', 'sge': 'an SGE'}
#: Stage names of the two families (stage 1 / stage 2 with the refiner).
STAGES = {'lags': ('f1', 'f3'), 'sge': ('f1p7', 'f3p5')}
#: Written into the converted checkpoint's ``meta`` so a second conversion is refused clearly.
CONVERTER_TAG = 'lags.release.checkpoint'


@dataclass(frozen=True)
class ReleasedVariant:
    """What a released checkpoint is: method family, image backbone, dataset and stage."""

    backbone: str  # 'v99' | 'r50'
    dataset: str  # 'nuscenes' | 'waymo'
    # LaGS: 'f1' (single frame, stage 1) | 'f3' (tracking with the ST-Refiner, stage 2);
    # SGE: 'f1p7' (stage 1) | 'f3p5' (stage 2, with the ST-Refiner)
    stage: str
    num_occ_classes: int
    family: str = 'lags'  # 'lags' | 'sge' (the streaming successor)

    @property
    def name(self) -> str:
        data = 'nusc' if self.dataset == 'nuscenes' else self.dataset
        if self.family == 'sge':
            return f'sge-{self.backbone}-{data}-{self.stage}'
        return f'lags_2s-{self.backbone}-{data}-{self.stage}'


@dataclass(frozen=True)
class ReleasedBlock:
    """One block of the released model.

    Args:
        released: the released top-level key prefixes this block consumes (each ending in ``.``).
        ours: the block's module path in our detector (prefix of its converted keys, ending in ``.``).
        convert: the block's adapter (one of :mod:`lags.release.adapters`), called as
            ``convert(parts, variant)`` with ``parts`` = {released prefix: its keys with that prefix
            removed}; returns the block's state dict relative to ``ours``.
        optional: the block may be absent (the refiner in stage-1 checkpoints).
    """

    released: tuple[str, ...]
    ours: str
    convert: Callable[[adapters.Parts, ReleasedVariant], dict[str, Tensor]]
    optional: bool = False


#: The released model, block by block (README "Model zoo"; docs/parity.md lists the mapping).
BLOCKS: tuple[ReleasedBlock, ...] = (
    ReleasedBlock(('img_backbone.',), 'img_backbone.', adapters.img_backbone),
    ReleasedBlock(('img_neck.',), 'img_neck.', adapters.img_neck),
    ReleasedBlock(('depth_net.',), 'view_transformer.depth_head.', adapters.depth_net),
    ReleasedBlock(('voxel_backbone.',), 'voxel_backbone.', adapters.voxel_backbone),
    ReleasedBlock(ENCODER_PREFIXES, 'encoder.', adapters.encoder),
    ReleasedBlock(('tracking_head.', *TOP_LEVEL_PREFIXES), 'decoder.head.', adapters.decoder),
    ReleasedBlock((REFINER_PREFIX,), 'refiner.', adapters.refiner, optional=True),
)


#: SGE's released model: LaGS's blocks with the encoder decoding only the fine stream, plus the
#: feature-aware ego-motion compensation (absent in the identity-EMC ablation) in the encoder.
SGE_BLOCKS: tuple[ReleasedBlock, ...] = tuple(
    ReleasedBlock(b.released, b.ours, adapters.sge_encoder) if b.ours == 'encoder.' else b for b in BLOCKS
) + (ReleasedBlock((EMC_PREFIX,), 'encoder.ego_motion.', adapters.ego_motion, optional=True),)
BLOCKS_BY_FAMILY = {'lags': BLOCKS, 'sge': SGE_BLOCKS}


#: Finer rows for parameter reports (``count_params.py --official``): released prefixes -> our module.
PARAMETER_ROWS: tuple[tuple[tuple[str, ...], str], ...] = (
    (('img_backbone.',), 'img_backbone.'),
    (('img_neck.',), 'img_neck.'),
    (('depth_net.',), 'view_transformer.depth_head.'),
    (('voxel_backbone.',), 'voxel_backbone.'),
    (('gaussian_pyramid_projs.',), 'encoder.query_projs.'),
    (('voxel_transformer.',), 'encoder.transformer.'),
    (('cls_decoder_gauss.', 'reg_decoder_gauss.', 'emb_decoder_gauss.'), 'encoder.heads.'),
    (('voxel_aggregate.', 'voxel_fuse.', 'voxel_predictor.'), 'encoder.merge.'),
    (('tracking_head.', 'reference_points.', 'query_embedding.', 'query_feat_embedding.'), 'decoder.'),
    ((REFINER_PREFIX,), 'refiner.'),
)


#: SGE's rows: LaGS's and the ego-motion compensation.
SGE_PARAMETER_ROWS = PARAMETER_ROWS + (((EMC_PREFIX,), 'encoder.ego_motion.'),)


def detect_family(keys, source: str = 'checkpoint', family: str | None = None) -> str:
    """``'sge'`` when the keys hold the ego-motion compensation or the fine Gaussian decoders without the
    coarse ones (SGE removes them), else ``'lags'``; ``family`` (``--variant``) must agree with the keys."""
    keys = list(keys)
    has_emc = any(k.startswith(EMC_PREFIX) for k in keys)
    has_coarse = any(k.startswith(COARSE_DECODER_PREFIX) for k in keys)
    has_fine = any(k.startswith(FINE_DECODER_PREFIX) for k in keys)
    if has_emc and has_coarse:
        raise ReleasedKeyError(
            f'{source}: holds both {EMC_PREFIX}* (SGE) and {COARSE_DECODER_PREFIX}* (LaGS): neither release'
        )
    detected = 'sge' if has_emc or (has_fine and not has_coarse) else 'lags'
    if family is not None:
        if family not in FAMILIES:
            raise ReleasedKeyError(f'variant {family!r} is not one of {FAMILIES}')
        if family != detected:
            why = (
                f'it has no {SGE_MARKER!r} and holds the coarse Gaussian decoders {COARSE_DECODER_PREFIX}*'
                if detected == 'lags'
                else f'it lacks the coarse Gaussian decoders {COARSE_DECODER_PREFIX}*'
                + (f' and holds {SGE_MARKER!r}' if has_emc else '')
            )
            raise ReleasedKeyError(
                f'{source}: given as {FAMILY_NAMES[family]} checkpoint (--variant {family}), but {why}: '
                f'{FAMILY_NAMES[detected]} checkpoint'
            )
    return detected


def parameter_rows(keys) -> tuple[tuple[tuple[str, ...], str], ...]:
    """The parameter-report rows of a released key set (a manifest's or a checkpoint's)."""
    return SGE_PARAMETER_ROWS if detect_family(keys) == 'sge' else PARAMETER_ROWS


def detect_variant(
    state: Mapping[str, Tensor], source: str = 'checkpoint', family: str | None = None
) -> ReleasedVariant:
    """Family, backbone, dataset and stage of a released state dict (from its keys and one class-count
    shape); ``family`` forces LaGS / SGE (it must agree with the keys)."""
    if V99_MARKER in state:
        backbone = 'v99'
    elif R50_MARKER in state:
        backbone = 'r50'
    else:
        raise ReleasedKeyError(
            f'{source}: neither {V99_MARKER!r} (VoVNet-99) nor {R50_MARKER!r} (ResNet-50) is in its '
            'state dict: not a released LaGS checkpoint'
        )
    if OCC_CLASSES_KEY not in state:
        raise ReleasedKeyError(f'{source}: {OCC_CLASSES_KEY!r} is missing: not a released LaGS checkpoint')
    num_classes = int(state[OCC_CLASSES_KEY].shape[0])
    if num_classes not in DATASET_BY_OCC_CLASSES:
        raise ReleasedKeyError(
            f'{source}: {OCC_CLASSES_KEY!r} has {num_classes} classes; the released models have '
            f'{sorted(DATASET_BY_OCC_CLASSES)} (nuScenes / Waymo)'
        )
    family = detect_family(state, source, family)
    stage = STAGES[family][int(any(k.startswith(REFINER_PREFIX) for k in state))]
    return ReleasedVariant(backbone, DATASET_BY_OCC_CLASSES[num_classes], stage, num_classes, family)


def read_released_checkpoint(path: str, raw: bool = False) -> tuple[dict[str, Tensor], dict]:
    """The weights of a released Lightning checkpoint and the checkpoint's other top-level entries.

    Args:
        path: the ``.ckpt`` file.
        raw: take the raw weights (``current_model_state``) instead of the EMA ones (``state_dict``,
            what the authors evaluate).

    Raises:
        FileNotFoundError / ReleasedKeyError: no such file; not a Lightning checkpoint; an mmengine
            checkpoint (already converted); ``raw`` without ``current_model_state``.
    """
    if not osp.isfile(path):
        raise FileNotFoundError(f'official checkpoint {path} does not exist')
    try:
        # Lightning checkpoints pickle loop and callback states, which weights_only refuses; this
        # trusts the file, as loading any Lightning checkpoint does.
        ckpt = torch.load(path, map_location='cpu', weights_only=False)
    except Exception as err:  # any unreadable file is reported the same way
        raise ReleasedKeyError(
            f'{path}: cannot be read as a torch checkpoint ({type(err).__name__}: {err})'
        ) from err
    if not isinstance(ckpt, Mapping):
        raise ReleasedKeyError(f'{path}: holds a {type(ckpt).__name__}, not a Lightning checkpoint dict')
    meta = ckpt.get('meta')
    if isinstance(meta, Mapping) and meta.get('converted_by') == CONVERTER_TAG:
        raise ReleasedKeyError(
            f'{path}: is already a converted mmengine checkpoint (meta.source={meta.get("source")})'
        )
    if EMA_STATE_KEY not in ckpt or not isinstance(ckpt[EMA_STATE_KEY], Mapping):
        raise ReleasedKeyError(
            f'{path}: no {EMA_STATE_KEY!r} dict (top-level keys {sorted(map(str, ckpt))[:12]}): '
            'not a Lightning checkpoint of LaGS'
        )
    if not any(marker in ckpt for marker in LIGHTNING_MARKERS) and isinstance(meta, Mapping):
        raise ReleasedKeyError(
            f'{path}: has an mmengine-style "meta" and none of the Lightning keys {LIGHTNING_MARKERS}: this '
            'looks like an mmengine checkpoint, which load_from / tools/test.py take directly'
        )
    key = RAW_STATE_KEY if raw else EMA_STATE_KEY
    if key not in ckpt:
        raise ReleasedKeyError(
            f'{path}: --raw asks for {RAW_STATE_KEY!r}, which this checkpoint lacks (it was saved without '
            'EMA weight averaging, or stripped); convert without --raw'
        )
    state = {str(k): v for k, v in ckpt[key].items()}
    not_tensors = [k for k, v in state.items() if not isinstance(v, Tensor)]
    if not_tensors:
        raise ReleasedKeyError(f'{path}: {key} entries {not_tensors[:10]} are not tensors')
    extras = {k: v for k, v in ckpt.items() if k not in (EMA_STATE_KEY, RAW_STATE_KEY)}
    return state, extras


def convert_released_state(
    state: Mapping[str, Tensor], source: str = 'checkpoint', family: str | None = None
) -> OrderedDict:
    """Maps every key of a released state dict to our detector's keys (:data:`BLOCKS`; an SGE
    checkpoint, detected or forced by ``family``: :data:`SGE_BLOCKS`).

    Returns:
        OrderedDict: our keys -> tensors (every released value lands in exactly one of them).

    Raises:
        ReleasedKeyError: keys no block owns, a required block that is absent, or a block mapping that
            leaves keys unconverted.
    """
    variant = detect_variant(state, source, family)
    blocks = BLOCKS_BY_FAMILY[variant.family]
    owned: dict[str, str] = {}
    for block in blocks:
        for prefix in block.released:
            owned[prefix] = block.ours
    stray = [k for k in state if not any(k.startswith(p) for p in owned)]
    if stray:
        raise ReleasedKeyError(
            f'{source}: unexpected key(s) no block of the released model owns: {stray[:20]}'
        )
    out: OrderedDict[str, Tensor] = OrderedDict()
    for block in blocks:
        parts = {
            prefix: {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            for prefix in block.released
        }
        if not any(parts.values()):
            if block.optional:
                continue
            raise ReleasedKeyError(f'{source}: missing block {block.released} (no key starts with it)')
        converted = block.convert(parts, variant)
        for key, value in converted.items():
            out[block.ours + key] = value
    return out


def check_fits_model(converted: Mapping[str, Tensor], model: nn.Module, source: str = 'checkpoint') -> None:
    """Raises :class:`ReleasedKeyError` unless ``converted`` loads strictly into ``model``: it names the
    missing keys, the unexpected keys and every shape mismatch (a Waymo checkpoint given a nuScenes config
    shows up as the class-count layers)."""
    fit = checkpoint_fit(model.state_dict(), converted)
    if not fit.exact:
        raise ReleasedKeyError(f'{source} does not fit the model of the config:\n{fit.describe()}')


def check_dataset(variant: ReleasedVariant, num_occ_classes: int, config: str) -> None:
    """Refuses a checkpoint of the other dataset before any shape is compared."""
    if variant.num_occ_classes != num_occ_classes:
        raise ReleasedKeyError(
            f'the checkpoint is a {variant.dataset} model ({variant.num_occ_classes} occupancy classes) but '
            f'{config} builds {num_occ_classes} classes: use the '
            f'{"Waymo" if variant.dataset == "waymo" else "nuScenes"} config'
        )


def model_family(model: nn.Module) -> str:
    """``'sge'`` for a model whose encoder keeps a fine-Gaussian memory (``SGEEncoder``), else ``'lags'``."""
    encoder = getattr(model, 'encoder', None)
    return 'sge' if hasattr(encoder, 'ego_motion') and hasattr(encoder, 'decode_streams') else 'lags'


def check_family(variant: ReleasedVariant, model: nn.Module, config: str) -> None:
    """Refuses a LaGS checkpoint for an SGE config and vice versa, before any key is compared."""
    family = model_family(model)
    if variant.family != family:
        hint = 'configs/sge/sge_*' if variant.family == 'sge' else 'configs/lags/lags-2s_*'
        raise ReleasedKeyError(
            f'the checkpoint is {FAMILY_NAMES[variant.family]} release ({variant.name}) but {config} builds '
            f'{FAMILY_NAMES[family]} model ({type(model.encoder).__name__}): use a {hint} config'
        )


def sha256_of(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, 'rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            digest.update(chunk)
    return digest.hexdigest()


def save_converted(path: str, state: Mapping[str, Tensor], meta: dict) -> None:
    """Writes ``{'state_dict': state, 'meta': meta}`` atomically (temporary file, then ``os.replace``)."""
    out_dir = osp.dirname(osp.abspath(path))
    os.makedirs(out_dir, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix='.convert-', suffix='.pth', dir=out_dir)
    os.close(fd)
    try:
        torch.save({'state_dict': OrderedDict(state), 'meta': dict(meta, converted_by=CONVERTER_TAG)}, tmp)
        os.replace(tmp, path)
    finally:
        if osp.exists(tmp):
            os.remove(tmp)
