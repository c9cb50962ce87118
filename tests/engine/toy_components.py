"""A toy model, dataset and metric for the plumbing tests (runner, resume, DDP, mim).

They are registered under ``LaGSToy*`` names in mmdet3d's registries; configs import this module
through ``custom_imports`` with ``tests/engine`` on ``PYTHONPATH``.
"""

from __future__ import annotations

import json
import math
import os

import torch
from mmdet3d.registry import DATASETS, METRICS, MODELS
from mmengine.dist import get_rank
from mmengine.evaluator import BaseMetric
from mmengine.logging import MessageHub
from mmengine.model import BaseModel
from torch import nn
from torch.utils.data import Dataset


@DATASETS.register_module()
class LaGSToyDataset(Dataset):
    """``length`` samples of a fixed linear regression problem, deterministic in ``seed``."""

    def __init__(self, length: int = 16, dim: int = 4, seed: int = 0, pipeline=None, test_mode=False) -> None:
        generator = torch.Generator().manual_seed(seed)
        self.inputs = torch.randn(length, dim, generator=generator)
        weight = torch.arange(1, dim + 1, dtype=torch.float32)
        self.targets = self.inputs @ weight
        self.metainfo = dict(classes=('toy',))

    def __len__(self) -> int:
        return len(self.inputs)

    def __getitem__(self, index: int) -> dict:
        return dict(inputs=self.inputs[index], target=self.targets[index], index=index)


@MODELS.register_module()
class LaGSToyModel(BaseModel):
    """y = w . x + b with an MSE loss; ``predict`` returns the sample indices it saw.

    Fault injection and stage-2 stand-ins for the engine tests (all off by default):

    Args:
        nan_iters: 0-based training iterations (``runner.iter``) whose ``loss_mse`` is NaN.
        nan_ranks: ranks that get the NaN (default: all).
        aux_weight: adds ``loss_aux = aux_weight * mean|y|`` (a second, finite loss term).
        with_refiner: a ``refiner`` submodule (1 -> 1 linear) after the regression, like
            LaGS's stage-2 ``refiner`` that a stage-1 checkpoint lacks.
    """

    def __init__(
        self,
        dim: int = 4,
        nan_iters: list[int] | None = None,
        nan_ranks: list[int] | None = None,
        aux_weight: float | None = None,
        with_refiner: bool = False,
        data_preprocessor=None,
        init_cfg=None,
    ) -> None:
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.linear = nn.Linear(dim, 1)
        self.refiner = nn.Linear(1, 1) if with_refiner else None
        self.nan_iters = set(nan_iters or ())
        self.nan_ranks = None if nan_ranks is None else set(nan_ranks)
        self.aux_weight = aux_weight

    def _loss_factor(self) -> float:
        iteration = MessageHub.get_current_instance().get_info('iter')
        rank_hit = self.nan_ranks is None or get_rank() in self.nan_ranks
        return math.nan if iteration in self.nan_iters and rank_hit else 1.0

    def forward(self, inputs, target=None, index=None, mode: str = 'tensor'):
        inputs = torch.stack(inputs) if isinstance(inputs, (list, tuple)) else inputs
        output = self.linear(inputs)
        if self.refiner is not None:
            output = self.refiner(output)
        output = output.squeeze(-1)
        if mode == 'loss':
            target = torch.stack(target) if isinstance(target, (list, tuple)) else target
            losses = dict(loss_mse=((output - target) ** 2).mean() * self._loss_factor())
            if self.aux_weight is not None:
                losses['loss_aux'] = self.aux_weight * output.abs().mean()
            return losses
        if mode == 'predict':
            indices = index.tolist() if torch.is_tensor(index) else list(index)
            return [dict(index=int(i), pred=float(p)) for i, p in zip(indices, output.detach())]
        return output


@METRICS.register_module()
class LaGSToyMetric(BaseMetric):
    """Records which sample indices reached ``compute_metrics`` (after the cross-rank merge)."""

    def __init__(self, record_file: str | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.record_file = record_file

    def process(self, data_batch, data_samples) -> None:
        for sample in data_samples:
            self.results.append(dict(index=sample['index'], rank=get_rank()))

    def compute_metrics(self, results: list) -> dict:
        if self.record_file:
            os.makedirs(os.path.dirname(self.record_file), exist_ok=True)
            with open(self.record_file, 'w') as f:
                json.dump(results, f)
        return dict(num_samples=len(results))
