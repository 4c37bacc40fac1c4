"""What a control step carries to the next: saved and put back, so a step can be taken ahead.

The service computes the slave's next command before its packet arrives (``service/ahead.py``)
and must then leave the controller exactly as it was: the command may never be used. Every
class whose state a step changes names its attributes in two class tuples:

* ``STEP_STATE``: what a step changes and a later step reads (integrators, filters, counters,
  held samples). :func:`save` copies them; :func:`restore` puts copies back. An attribute that
  holds another such object (with ``STEP_STATE`` of its own) is saved through it, by identity.
* ``NOT_STEP_STATE``: what never changes after construction (settings, matrices, the model) or
  is scratch a step overwrites before it reads it (preallocated buffers, a solver whose result
  depends only on the data it is given).

Every attribute is in exactly one of them (``tests/test_compute_ahead_state.py`` checks the
classification of each object and that a step, put back, leaves no trace), so an attribute a
later change adds is either saved or its author said why it need not be.

Copies: arrays, lists, dicts, sets and deques are copied one level deep. A container whose
elements a step modifies in place must not be in ``STEP_STATE`` as is (none is: the sway
observer's history holds arrays it only ever replaces).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

_IMMUTABLE = (int, float, bool, str, bytes, tuple, frozenset, type(None), np.generic)


@dataclass(frozen=True)
class Saved:
    """The step state of one object (see :func:`save`)."""

    owner: type
    values: tuple[tuple[str, Any], ...]


def _copy(value: Any) -> Any:
    copier = _COPIERS.get(type(value))
    if copier is None:
        copier = _copier(type(value))
        _COPIERS[type(value)] = copier
    return copier(value)


def _unchanged(value: Any) -> Any:
    return value


def _copy_deque(value: deque[Any]) -> deque[Any]:
    return deque(value, maxlen=value.maxlen)


def _copier(kind: type) -> Callable[[Any], Any]:
    """How a value of this type is copied: it depends on the type alone, so it is looked up
    once per type (a step's state is saved and put back every cycle)."""
    if hasattr(kind, "STEP_STATE"):
        return save
    if issubclass(kind, np.ndarray):
        return np.ndarray.copy
    if issubclass(kind, deque):
        return _copy_deque
    if issubclass(kind, list | dict | set):
        return kind
    if issubclass(kind, _IMMUTABLE) or _frozen_dataclass_type(kind):
        return _unchanged
    raise TypeError(f"cannot save a {kind.__name__} as step state: give it a STEP_STATE of its own")


_COPIERS: dict[type, Callable[[Any], Any]] = {}


def _frozen_dataclass_type(kind: type) -> bool:
    params = getattr(kind, "__dataclass_params__", None)
    return params is not None and bool(params.frozen)


def save(obj: Any) -> Saved:
    """A copy of ``obj``'s ``STEP_STATE`` (and of the objects it holds that have one)."""
    return Saved(type(obj), tuple([(name, _copy(getattr(obj, name))) for name in obj.STEP_STATE]))


def restore(obj: Any, saved: Saved, *, last_use: bool = False) -> None:
    """Put ``obj`` back to ``saved`` (copies again, so ``saved`` can be restored once more).

    ``last_use``: ``saved`` is never used again, so its copies are handed over as they are
    (no second copy: this is the reply path's restore of a step computed ahead)."""
    if saved.owner is not type(obj):
        raise TypeError(f"state of a {saved.owner.__name__} given to a {type(obj).__name__}")
    for name, value in saved.values:
        if isinstance(value, Saved):
            restore(getattr(obj, name), value, last_use=last_use)
        else:
            setattr(obj, name, value if last_use else _copy(value))


__all__ = ["Saved", "restore", "save"]
