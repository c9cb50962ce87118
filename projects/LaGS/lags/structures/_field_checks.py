"""Checks and field-wise operations shared by the typed per-row state dataclasses.

:class:`LaGSTrackInstances` (tracks) and :class:`LaGSGaussianMemory` (SGE's Gaussians) are frozen
dataclasses whose fields are all tensors with the row axis first; their shapes are symbolic (a
symbol is a size every field that names it must agree on) and are checked where a state is made,
because the state crosses frames and a wrong shape must fail there rather than frames later.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import ClassVar, TypeVar

import torch
from torch import Tensor

_T = TypeVar('_T', bound='TensorFields')


def size_of(shapes: Mapping[str, tuple[str, ...]], symbol: str) -> property:
    """A read-only property: the size ``symbol``, read from the first field whose shape names it."""
    name, axis = next((name, shape.index(symbol)) for name, shape in shapes.items() if symbol in shape)
    return property(lambda self: getattr(self, name).shape[axis], doc=f'{symbol}: axis {axis} of ``{name}``.')


class TensorFields:
    """Mixin of a frozen dataclass whose fields are tensors, declared in the order of ``_SHAPES``.

    Class attributes the dataclass sets (plain attributes, not dataclass fields):
        _SHAPES: field -> symbolic shape, e.g. ``('Q', 'C')``; the first axis is the row axis.
        _FIXED_SIZES: symbol -> size known in advance (e.g. ``{'3': 3}``).
        _INT_FIELDS / _BOOL_FIELDS / _FLOAT_FIELDS: fields that must be int64 / bool / floating point.
        _SAME_DEVICE: whether all fields must be on one device.
    """

    _SHAPES: ClassVar[dict[str, tuple[str, ...]]] = {}
    _FIXED_SIZES: ClassVar[dict[str, int]] = {}
    _INT_FIELDS: ClassVar[tuple[str, ...]] = ()
    _BOOL_FIELDS: ClassVar[tuple[str, ...]] = ()
    _FLOAT_FIELDS: ClassVar[tuple[str, ...]] = ()
    _SAME_DEVICE: ClassVar[bool] = False

    def __post_init__(self) -> None:
        """Raises TypeError / ValueError naming the field whose type, shape, dtype or device is wrong."""
        cls = type(self).__name__
        sizes: dict[str, int] = dict(self._FIXED_SIZES)
        for name, symbols in self._SHAPES.items():
            value = getattr(self, name)
            if not isinstance(value, Tensor):
                raise TypeError(f'{cls}.{name} must be a Tensor, got {type(value).__name__}')
            ok = value.dim() == len(symbols)
            if ok:
                for sym, dim in zip(symbols, value.shape):
                    if sizes.setdefault(sym, dim) != dim:
                        ok = False
            if not ok:
                known = tuple(sizes.get(s, s) for s in symbols)
                raise ValueError(
                    f'{cls}.{name} must have shape {known} (symbolic {symbols}), got {tuple(value.shape)}'
                )
        kinds = (
            (self._INT_FIELDS, 'int64', lambda t: t.dtype == torch.int64),
            (self._BOOL_FIELDS, 'bool', lambda t: t.dtype == torch.bool),
            (self._FLOAT_FIELDS, 'floating point', Tensor.is_floating_point),
        )
        for names, kind, ok_dtype in kinds:
            for name in names:
                if not ok_dtype(getattr(self, name)):
                    raise ValueError(f'{cls}.{name} must be {kind}, got {getattr(self, name).dtype}')
        if self._SAME_DEVICE:
            devices = {name: getattr(self, name).device for name in self._SHAPES}
            if len(set(devices.values())) > 1:
                raise ValueError(f'{cls} fields are on different devices: {devices}')

    # ------------------------------------------------------------------ sizes
    def __len__(self) -> int:
        """Rows (the first axis of every field)."""
        return getattr(self, next(iter(self._SHAPES))).shape[0]

    @property
    def device(self) -> torch.device:
        return getattr(self, next(iter(self._SHAPES))).device

    def fields(self) -> dict[str, Tensor]:
        """Field name -> tensor, in declaration order."""
        return {name: getattr(self, name) for name in self._SHAPES}

    # ------------------------------------------------------------------ field-wise operations
    def replace(self: _T, **changes: Tensor) -> _T:
        """A copy with some fields replaced (shapes are validated again)."""
        unknown = set(changes) - set(self._SHAPES)
        if unknown:
            raise KeyError(
                f'{type(self).__name__} has no field(s) {sorted(unknown)}; fields: {list(self._SHAPES)}'
            )
        return dataclasses.replace(self, **changes)

    def detach(self: _T) -> _T:
        """A copy whose tensors are cut from the autograd graph (the state carried between frames)."""
        return type(self)(**{k: v.detach() for k, v in self.fields().items()})

    def to(self: _T, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> _T:
        """Moves all fields to ``device``; casts only the floating-point fields to ``dtype``."""
        out = {}
        for k, v in self.fields().items():
            out[k] = v.to(
                device=device, dtype=dtype if (dtype is not None and v.is_floating_point()) else None
            )
        return type(self)(**out)
