"""``PanopticClasses``: the one mapping between dataset classes and the decoder's logits.

The decoder has one logit per thing class (instance queries) and one per stuff class (semantic
queries); ``free`` has none (it is "no mask fires"). The criterion, the panoptic fusion and the
refiner loss all translate between dataset classes and logit indices through this one object.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

#: Instance id (in ``gt_pano_inst``, GT instance ids and query assignments) meaning "no instance":
#: instance ids are positive, so a query without ground truth carries this id.
NO_GT = 0


def thing_logit_index(labels: Tensor, thing_classes: Sequence[int]) -> Tensor:
    """Dataset classes (any shape, int) -> index of their thing logit; ``len(thing_classes)`` (the
    "background" index) for every class that is not a thing class."""
    labels = labels.long()
    thing = torch.as_tensor(list(thing_classes), dtype=torch.long, device=labels.device)
    hits = labels[..., None] == thing  # (..., K_t)
    background = torch.full_like(labels, len(thing))
    return torch.where(hits.any(-1), hits.float().argmax(-1), background)


@dataclass(frozen=True)
class PanopticClasses:
    """Thing / stuff / free classes of a dataset.

    Attributes:
        thing: dataset class of each instance-query logit (nuScenes: 1..10).
        stuff: dataset class of each semantic-query logit (nuScenes: 0, 11..16).
        free: the free class (nuScenes: 17).
    """

    thing: tuple[int, ...]
    stuff: tuple[int, ...]
    free: int

    def __post_init__(self) -> None:
        thing = tuple(int(c) for c in self.thing)
        stuff = tuple(int(c) for c in self.stuff)
        free = int(self.free)
        if len(set(thing)) != len(thing) or len(set(stuff)) != len(stuff):
            raise ValueError(f'thing_classes {thing} and stuff_classes {stuff} must not repeat a class')
        if set(thing) & set(stuff) or free in set(thing) | set(stuff) or min((*thing, *stuff, free)) < 0:
            raise ValueError(
                f'thing_classes {thing}, stuff_classes {stuff} and free_label {free} must be disjoint, '
                'non-negative dataset classes'
            )
        object.__setattr__(self, 'thing', thing)
        object.__setattr__(self, 'stuff', stuff)
        object.__setattr__(self, 'free', free)

    @classmethod
    def of(cls, thing: Sequence[int], stuff: Sequence[int], free: int) -> PanopticClasses:
        """Builds from any sequences (config lists or tuples)."""
        return cls(tuple(thing), tuple(stuff), free)

    @property
    def num_thing(self) -> int:
        """K_t: instance-query logits; also the "background" logit index of the thing classes."""
        return len(self.thing)

    @property
    def num_stuff(self) -> int:
        """K_s: semantic-query logits."""
        return len(self.stuff)

    def thing_index(self, labels: Tensor) -> Tensor:
        """Dataset classes (any shape, int) -> thing-logit index; ``num_thing`` for non-thing classes."""
        return thing_logit_index(labels, self.thing)

    def is_thing(self, labels: Tensor) -> Tensor:
        """Bool mask of the dataset classes in ``labels`` that are thing classes."""
        return torch.isin(labels.long(), torch.as_tensor(self.thing, device=labels.device))

    def thing_label(self, index: Tensor) -> Tensor:
        """Thing-logit indices (in [0, K_t)) -> dataset classes."""
        return torch.as_tensor(self.thing, dtype=torch.long, device=index.device)[index.long()]

    def stuff_label(self, index: Tensor) -> Tensor:
        """Stuff-logit indices (in [0, K_s)) -> dataset classes."""
        return torch.as_tensor(self.stuff, dtype=torch.long, device=index.device)[index.long()]
