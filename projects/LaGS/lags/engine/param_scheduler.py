"""``LaGSOneCycleLR``: the paper's OneCycle schedule with a warm-up given in iterations."""

from __future__ import annotations

from mmdet3d.registry import PARAM_SCHEDULERS
from mmengine.optim.scheduler import OneCycleLR


@PARAM_SCHEDULERS.register_module()
class LaGSOneCycleLR(OneCycleLR):
    """One-cycle learning rate whose rising phase lasts ``warmup_iters`` steps.

    mmengine's ``OneCycleLR`` expresses the warm-up as a fraction (``pct_start``) of the whole
    run and takes one peak value for every parameter group. The paper uses "OneCycle with 500
    linear warm-up iterations" and a 10x smaller backbone learning rate, so here:

    - ``pct_start = warmup_iters / total_steps``, computed once the step count is known (also
      after ``convert_to_iter_based`` turns epochs into iterations);
    - ``eta_max=None`` (default) makes each group's configured ``lr`` its own peak, so
      ``paramwise_cfg`` multipliers (backbone ``lr_mult=0.1``) survive the schedule.

    The authors' release instead steps a cosine OneCycle once per epoch (``by_epoch=True``,
    ``total_steps = max_epochs + 1``, ``pct_start = 1 / max_epochs``, ``div_factor=1``,
    ``final_div_factor=1e3``) and chains mmengine's ``LinearLR`` for the 500-iteration warm-up
    (configs/_base_/schedules/release_onecycle_12e.py); ``pct_start`` given here is used as is and
    ``warmup_iters`` is then ignored.

    Args:
        optimizer: the wrapped optimizer.
        warmup_iters: steps of the rising phase (paper: 500).
        eta_max: peak learning rate(s); ``None`` = each group's ``lr``.
        anneal_strategy: 'linear' (paper: linear warm-up) or 'cos', for both phases.
        pct_start: fraction of ``total_steps`` in the rising phase; None (default) derives it from
            ``warmup_iters``.
        **kwargs: ``div_factor``, ``final_div_factor``, ``begin``, ``end``, ``by_epoch``...
    """

    def __init__(
        self,
        optimizer,
        warmup_iters: int = 500,
        eta_max: float | list[float] | None = None,
        total_steps: int | None = None,
        begin: int = 0,
        end: int = 10**9,
        anneal_strategy: str = 'linear',
        pct_start: float | None = None,
        **kwargs,
    ) -> None:
        steps = total_steps if total_steps is not None else end - begin
        if steps <= 1:
            raise ValueError(f'LaGSOneCycleLR needs at least 2 steps, got total_steps={steps}')
        if warmup_iters < 0:
            raise ValueError(f'warmup_iters must be >= 0, got {warmup_iters}')
        if pct_start is None:
            # mmengine wants the warm-up phase to end at a step >= 1 and before the last one.
            pct_start = min(max(warmup_iters, 2) / steps, 0.99)
        elif not 0.0 <= pct_start <= 1.0:
            raise ValueError(f'pct_start must be in [0, 1], got {pct_start}')
        if eta_max is None:
            eta_max = [group['lr'] for group in optimizer.param_groups]
        super().__init__(
            optimizer,
            eta_max=eta_max,
            total_steps=steps,
            pct_start=float(pct_start),
            anneal_strategy=anneal_strategy,
            begin=begin,
            end=end,
            **kwargs,
        )
