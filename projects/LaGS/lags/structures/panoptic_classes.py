"""``PanopticClasses``: the one mapping between dataset classes and the decoder's logits.

The decoder has one logit per thing class (instance queries) and one per *semantic* class
(semantic queries). By default (the paper's text) the semantic classes are the stuff classes and
``free`` has no logit (it is "no mask fires"); the released models instead classify their semantic
queries over every class, thing classes and ``free`` included (nuScenes 18, Waymo 16 logits). The
criterion, the panoptic fusion and the refiner loss all translate between dataset classes and logit
indices through this one object.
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
    """Thing / stuff / free classes of a dataset and the classes of the semantic-query logits.

    Attributes:
        thing: dataset class of each instance-query logit, in logit order (the released nuScenes
            models: (4, 10, 3, 9, 6, 2, 7, 5, 8, 1), the detection order car, truck, bus, trailer,
            motorcycle, bicycle, pedestrian, construction vehicle, traffic cone, barrier).
        stuff: the amorphous classes (nuScenes: 0, 11..16).
        free: the free class (nuScenes: 17).
        semantic: dataset class of each semantic-query logit, in logit order. ``None`` (the default)
            means ``stuff`` (the paper's text); the released models use every class in dataset
            order, ``free`` included (nuScenes ``tuple(range(18))``, Waymo ``tuple(range(16))``).
            Every stuff class must have a semantic logit; thing classes and ``free`` may.
    """

    thing: tuple[int, ...]
    stuff: tuple[int, ...]
    free: int
    semantic: tuple[int, ...] | None = None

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
        semantic = stuff if self.semantic is None else tuple(int(c) for c in self.semantic)
        known = set(thing) | set(stuff) | {free}
        if len(set(semantic)) != len(semantic) or not set(semantic) <= known:
            raise ValueError(
                f'semantic_classes {semantic} must not repeat a class and may only hold thing_classes '
                f'{thing}, stuff_classes {stuff} or free_label {free}'
            )
        missing = [c for c in stuff if c not in semantic]
        if missing:
            raise ValueError(
                f'semantic_classes {semantic} lack the stuff classes {missing}: only semantic queries '
                'can label stuff'
            )
        object.__setattr__(self, 'thing', thing)
        object.__setattr__(self, 'stuff', stuff)
        object.__setattr__(self, 'free', free)
        object.__setattr__(self, 'semantic', semantic)

    @classmethod
    def of(
        cls,
        thing: Sequence[int],
        stuff: Sequence[int],
        free: int,
        semantic: Sequence[int] | None = None,
    ) -> PanopticClasses:
        """Builds from any sequences (config lists or tuples); ``semantic=None`` means ``stuff``."""
        return cls(tuple(thing), tuple(stuff), free, None if semantic is None else tuple(semantic))

    @property
    def num_thing(self) -> int:
        """K_t: instance-query logits; also the "background" logit index of the thing classes."""
        return len(self.thing)

    @property
    def num_stuff(self) -> int:
        """Number of stuff classes (the semantic-query logits when ``semantic`` is the default)."""
        return len(self.stuff)

    @property
    def num_semantic(self) -> int:
        """K_s: semantic-query logits; also their "background" (no class) index."""
        return len(self.semantic)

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
        """Indices into ``stuff`` (in [0, num_stuff)) -> dataset classes."""
        return torch.as_tensor(self.stuff, dtype=torch.long, device=index.device)[index.long()]

    def semantic_label(self, index: Tensor) -> Tensor:
        """Semantic-logit indices (in [0, K_s)) -> dataset classes."""
        return torch.as_tensor(self.semantic, dtype=torch.long, device=index.device)[index.long()]

    def semantic_index(self, labels: Tensor) -> Tensor:
        """Dataset classes (any shape, int) -> semantic-logit index; ``num_semantic`` for classes
        without a semantic logit."""
        return thing_logit_index(labels, self.semantic)
