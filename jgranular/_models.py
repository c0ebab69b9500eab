"""The registry of memory models: ``simulate(..., memory=NAME)`` looks NAME up here.

Adding a model: write its module (a :class:`jgranular._memory.MemoryModel`) and add one line
below.
"""

from __future__ import annotations

from ._adhesion import Adhesion
from ._lagrangian import Lagrangian
from ._memory import MemoryModel
from ._nomemory import NoMemory

REGISTRY = {
    "adhesion": Adhesion,
    "lagrangian": Lagrangian,
    "none": NoMemory,
}

MEMORIES = tuple(REGISTRY)


def as_memory(memory):
    """A memory-model instance from a registered name or an instance.

    >>> as_memory("adhesion").name
    'adhesion'
    """
    if isinstance(memory, MemoryModel):
        return memory
    if isinstance(memory, str) and memory in REGISTRY:
        return REGISTRY[memory]()
    raise ValueError(f"memory must be one of {MEMORIES} or a memory model instance, "
                     f"got {memory!r}")
