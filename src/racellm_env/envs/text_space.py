"""A ``Text`` space whose batches Gymnasium's ``AsyncVectorEnv`` reads from shared memory at every step.

Gymnasium (1.4) decodes a ``Text`` batch from shared memory once, when the vector env is built, and hands
out that tuple after every later reset and step: the prompts would read as the blank initial buffer. For
:class:`PromptText` the batch is instead a :class:`LiveTexts` view that decodes the buffer when read, as a
``Box`` batch is a view of its buffer. With ``copy=True`` (the default) the vector env returns a deep copy
of it, a plain ``tuple`` of ``str`` like ``SyncVectorEnv``'s; with ``copy=False`` it returns the view.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import read_from_shared_memory


class PromptText(spaces.Text):
    """``gymnasium.spaces.Text`` that ``AsyncVectorEnv(shared_memory=True)`` reads correctly."""


class LiveTexts(Sequence):
    """The ``n`` texts held in a ``Text`` space's shared memory, decoded each time they are read."""

    def __init__(self, space: spaces.Text, shared_memory, n: int):
        self._codes = np.frombuffer(shared_memory.get_obj(), dtype=np.int32).reshape(n, space.max_length)
        self._characters = np.array(space.character_list)

    def __len__(self) -> int:
        return len(self._codes)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return tuple(self[i] for i in range(len(self))[index])
        codes = self._codes[index]
        return "".join(self._characters[codes[codes < len(self._characters)]].tolist())

    def __deepcopy__(self, memo) -> tuple[str, ...]:
        return tuple(self)

    def __eq__(self, other) -> bool:
        return tuple(self) == (tuple(other) if isinstance(other, LiveTexts) else other)

    def __repr__(self) -> str:
        return f"LiveTexts({tuple(self)!r})"


@read_from_shared_memory.register(PromptText)
def _read_live_texts(space: PromptText, shared_memory, n: int = 1) -> LiveTexts:
    return LiveTexts(space, shared_memory, n)
