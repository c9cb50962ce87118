"""``get_state`` / ``set_state`` of the stateful trackers (runtime tracker, association baselines).

A tracker carries a few attributes from one frame to the next (its tracks, the next id, the last
pose ...); everything else it holds is configuration. :class:`TrackerStateMixin` names the carried
attributes (``state_attrs``) and copies them out and in, so that a caller can run several sequences
over one tracker, or undo a frame that failed half-way (``LaGSInferencer``), without reaching into
the tracker's attributes.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, ClassVar


class TrackerStateMixin:
    """``get_state()`` / ``set_state(state)`` over the attributes listed in ``state_attrs``.

    A subclass lists every attribute that changes from frame to frame (what ``reset`` sets, plus
    counters kept across sequences); the unit tests check that nothing else changes while tracking.
    """

    #: Names of the attributes carried between frames.
    state_attrs: ClassVar[tuple[str, ...]] = ()

    def get_state(self) -> dict[str, Any]:
        """A deep copy of what the tracker carries between frames: ``{name: value}`` over
        ``state_attrs``. Later frames leave the returned dict as it is. Take it between frames of
        inference (tensors without an autograd graph)."""
        return copy.deepcopy({name: getattr(self, name) for name in self.state_attrs})

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Puts back a state from :meth:`get_state` (copied in: ``state`` itself is never changed by
        later frames); ``set_state(get_state())`` restores the tracker exactly.

        Raises:
            TypeError / ValueError: ``state`` is not a mapping, or its keys are not ``state_attrs``
                (the missing and the unknown keys named).
        """
        name = type(self).__name__
        if not isinstance(state, Mapping):
            raise TypeError(f'{name}.set_state needs a dict from get_state(), got {type(state).__name__}')
        missing = [k for k in self.state_attrs if k not in state]
        unknown = sorted(str(k) for k in state if k not in self.state_attrs)
        if missing or unknown:
            raise ValueError(
                f'{name}.set_state: the state must have exactly the keys {list(self.state_attrs)} '
                f'(as get_state() gives them); missing {missing}, unknown {unknown}'
            )
        for key, value in copy.deepcopy(dict(state)).items():
            setattr(self, key, value)
