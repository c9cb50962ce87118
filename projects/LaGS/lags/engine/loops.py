"""``LaGSValLoop`` / ``LaGSTestLoop``: mmengine's validation / test loops with the release's precision.

The authors' release evaluates as it trains, with Lightning's ``precision: bf16-mixed`` (nuScenes;
Waymo trains and evaluates in float32) and ``torch.float32_matmul_precision: high`` (TF32 matmuls and
convolutions on CUDA, both datasets): every forward of ``validation_step`` runs under
``torch.autocast(dtype=bfloat16)``, so the decoder's mask logits, class scores and the tracker's
refined scores are bf16 before their thresholds. These loops make that an option of the config::

    test_cfg = dict(type='LaGSTestLoop', autocast='bf16', float32_matmul_precision='high',
                    devices=('cuda',))

Why not mmengine's ``fp16=True``: it autocasts to float16 on CUDA (bf16 only on CPU), and its
``autocast(enabled=False)`` around the step would switch off any autocast entered outside it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch
from mmdet3d.registry import LOOPS
from mmengine.runner import TestLoop, ValLoop
from mmengine.runner.loops import _update_losses

#: ``autocast`` names -> dtypes.
AUTOCAST_DTYPES: dict[str, torch.dtype] = {'bf16': torch.bfloat16, 'fp16': torch.float16}
#: ``torch.set_float32_matmul_precision`` values ('high': TF32 on CUDA; 'highest': full float32).
MATMUL_PRECISIONS: tuple[str, ...] = ('highest', 'high', 'medium')


class LaGSPrecisionMixin:
    """The precision options shared by the loops (see the module doc), and their ``run`` / ``run_iter``.

    Args:
        runner, dataloader, evaluator: as mmengine's ``ValLoop`` / ``TestLoop``.
        autocast: ``'bf16'`` (the release's nuScenes evaluation), ``'fp16'`` or None (float32).
        float32_matmul_precision: ``torch.set_float32_matmul_precision`` for the loop's duration
            (restored afterwards; ``'high'``: TF32 on CUDA, the release's setting), None: unchanged.
        devices: device types (of the model's parameters) on which both apply; elsewhere the loop
            runs in float32 (e.g. ``('cuda',)``: bf16 on GPUs, float32 on CPU).
    """

    #: ``'val'`` or ``'test'``: names the hooks, the model's step and the loop's loss buffer.
    stage: str

    def __init__(
        self,
        runner,
        dataloader,
        evaluator,
        autocast: str | None = None,
        float32_matmul_precision: str | None = None,
        devices: Sequence[str] = ('cuda', 'cpu'),
    ) -> None:
        if autocast is not None and autocast not in AUTOCAST_DTYPES:
            raise ValueError(
                f'{type(self).__name__}: autocast must be one of {list(AUTOCAST_DTYPES)} or None, '
                f'got {autocast!r}'
            )
        if float32_matmul_precision is not None and float32_matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(
                f'{type(self).__name__}: float32_matmul_precision must be one of {list(MATMUL_PRECISIONS)} '
                f'or None, got {float32_matmul_precision!r}'
            )
        if isinstance(devices, str):
            devices = (devices,)
        self.autocast = autocast
        self.float32_matmul_precision = float32_matmul_precision
        self.devices = tuple(devices)
        # checked before the dataloader is built; fp16=False: the step's precision is ours alone
        super().__init__(runner, dataloader, evaluator, fp16=False)

    def _device_type(self) -> str:
        model = self.runner.model
        for param in model.parameters():
            return param.device.type
        return 'cpu'

    @contextlib.contextmanager
    def precision_context(self, device_type: str) -> Iterator[None]:
        """Autocast (if configured for ``device_type``) around one step."""
        if self.autocast is None or device_type not in self.devices:
            yield
            return
        with torch.autocast(device_type=device_type, dtype=AUTOCAST_DTYPES[self.autocast]):
            yield

    @contextlib.contextmanager
    def matmul_precision_context(self, device_type: str) -> Iterator[None]:
        """``float32_matmul_precision`` (if configured for ``device_type``) around a whole run."""
        if self.float32_matmul_precision is None or device_type not in self.devices:
            yield
            return
        before = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision(self.float32_matmul_precision)
        try:
            yield
        finally:
            torch.set_float32_matmul_precision(before)

    def run(self) -> dict:
        with self.matmul_precision_context(self._device_type()):
            return super().run()

    @torch.no_grad()
    def run_iter(self, idx, data_batch: Sequence[dict]) -> None:
        """mmengine's ``run_iter`` with the step under :meth:`precision_context` (mmengine's own wraps
        it in ``autocast(enabled=fp16)``, which would switch an outer autocast off)."""
        stage, loss_attr = self.stage, f'{self.stage}_loss'
        self.runner.call_hook(f'before_{stage}_iter', batch_idx=idx, data_batch=data_batch)
        with self.precision_context(self._device_type()):
            outputs = getattr(self.runner.model, f'{stage}_step')(data_batch)
        outputs, losses = _update_losses(outputs, getattr(self, loss_attr))
        setattr(self, loss_attr, losses)
        self.evaluator.process(data_samples=outputs, data_batch=data_batch)
        self.runner.call_hook(f'after_{stage}_iter', batch_idx=idx, data_batch=data_batch, outputs=outputs)


@LOOPS.register_module()
class LaGSValLoop(LaGSPrecisionMixin, ValLoop):
    """mmengine's ``ValLoop`` with the release's evaluation precision as an option (arguments:
    :class:`LaGSPrecisionMixin`; defaults: float32, torch's matmul precision untouched)."""

    stage = 'val'


@LOOPS.register_module()
class LaGSTestLoop(LaGSPrecisionMixin, TestLoop):
    """mmengine's ``TestLoop`` with the release's evaluation precision as an option (arguments:
    :class:`LaGSPrecisionMixin`; defaults: float32, torch's matmul precision untouched)."""

    stage = 'test'
