"""Where two object graphs differ: the controller's whole state compared value by value."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import clarabel
import numpy as np

from rsi_controller.control.compensator import Compensator
from rsi_controller.control.feedforward import MomentumQp
from rsi_controller.control.qp_active_set import ActiveSetSolver
from rsi_controller.dynamics import CellModel
from rsi_controller.dynamics.regressor import MomentumRegressor

#: Clarabel's objects (their module reads "builtins"): its workspace, settings and cones.
CLARABEL_TYPES = frozenset(
    type(x).__name__ for x in (clarabel.DefaultSettings(), clarabel.ZeroConeT(1))
) | {"DefaultSolver", "NonnegativeConeT"}


#: The QP's buffers, refilled before each use: a step that took the closed form leaves the
#: interior-point solver's as the last solve (perhaps one taken ahead) left them.
QP_BUFFERS = frozenset(("_p_data", "_a_data", "_b", "_h", "_coupling", "_kkt", "_kkt_rhs",
                        "_kkt_rhs2"))  # fmt: skip

#: The active-set shortcut's per-solve data, written by each solve before it is read (the
#: cycle's model too: its inertia, coupling and equality-only KKT, views of its KKT matrix; the
#: guesses' solves its search starts from), and its cache of each guess's index arrays (a pure
#: function of the guess).
ACTIVE_SET_SCRATCH = frozenset(("_a", "_kkt", "_edges", "_kkt_norm", "_lower", "_upper",
                                "_target", "_point", "_row_price", "_layouts", "inertia",
                                "coupling", "equality_kkt", "_tried"))  # fmt: skip


#: Values compared by ``==`` and nothing else, by exact type: the bulk of a graph's leaves.
_PLAIN = frozenset((int, bool, str, bytes, type(None)))
#: The attribute names left out of a class's instances (None: the whole object), per class.
_SKIPS: dict[tuple[type, frozenset[str]], frozenset[str] | None] = {}


def _skip(cls: type, skip_names: frozenset[str]) -> frozenset[str] | None:
    key = (cls, skip_names)
    if key not in _SKIPS:
        if issubclass(cls, CellModel | MomentumRegressor):
            _SKIPS[key] = None  # Pinocchio's workspace: scratch, the blocks a pure function of q
        else:
            # The state's name, not the state; the wall time a solve took.
            skip = {"revision", "_changes", "solve_time_s"} | skip_names
            if issubclass(cls, MomentumQp):
                skip |= QP_BUFFERS
            if issubclass(cls, ActiveSetSolver):
                skip |= ACTIVE_SET_SCRATCH
            if issubclass(cls, Compensator):
                skip.add("_q")  # the model's configuration, both arms written before each use
            _SKIPS[key] = frozenset(skip)
    return _SKIPS[key]


def _name(path: Any) -> str:
    """The path of a node, from the chain of (parent, kind, key) it was reached by."""
    parts = []
    while isinstance(path, tuple):
        path, kind, key = path
        parts.append(f".{key}" if kind == "." else f"[{key}]" if kind == "i" else f"[{key!r}]")
    return path + "".join(reversed(parts))


def _walk(
    a: Any, b: Any, path: Any, seen: set[int], skip_names: frozenset[str], out: list[str]
) -> None:
    """Append to ``out`` where the object graphs ``a`` and ``b`` differ (exact equality, arrays
    by value). Paths are put together only where they are reported."""
    if a is b:
        return
    cls = type(a)
    if cls is not type(b):
        out.append(f"{_name(path)}: {cls.__name__} vs {type(b).__name__}")
        return
    if cls in _PLAIN:
        if a != b:
            out.append(_name(path))
        return
    if isinstance(a, np.ndarray):
        # The same bytes are the same values (a cheap first look); else compared by value,
        # where -0.0 equals 0.0 and any NaN another.
        same_bytes = a.dtype == b.dtype and a.dtype.kind != "O" and a.shape == b.shape
        if same_bytes and a.tobytes() == b.tobytes():
            return
        if not (a.shape == b.shape and np.array_equal(a, b, equal_nan=True)):
            out.append(_name(path))
        return
    if isinstance(a, float):
        if not (a == b or (math.isnan(a) and math.isnan(b))):
            out.append(_name(path))
        return
    if isinstance(a, list | tuple | deque):
        if len(a) != len(b):
            out.append(f"{_name(path)}: length {len(a)} vs {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x is not y:
                _walk(x, y, (path, "i", i), seen, skip_names, out)
        return
    if isinstance(a, dict):
        if a.keys() != b.keys():
            out.append(f"{_name(path)}: keys")
            return
        for key in a:
            _walk(a[key], b[key], (path, "k", key), seen, skip_names, out)
        return
    if cls.__module__.startswith("rsi_controller") and hasattr(a, "__dict__"):
        if id(a) in seen:
            return
        seen.add(id(a))
        skip = _skip(cls, skip_names)
        if skip is None:
            return
        for name in vars(a).keys() - skip:
            _walk(getattr(a, name), getattr(b, name), (path, ".", name), seen, skip_names, out)
        return
    if isinstance(a, Callable):  # type: ignore[arg-type]
        return  # a log function, a bound method: behaviour, not state
    if cls.__name__ in CLARABEL_TYPES:
        return  # the solver's workspace and settings (scratch: refilled before each solve)
    if cls.__module__.startswith("lxml"):
        return  # the XML parser of a codec: configured once, no state between packets
    if a != b:
        out.append(_name(path))


def object_differences(a: Any, b: Any, skip: frozenset[str] = frozenset()) -> list[str]:
    """Paths (``Type.attr[i]...``) where ``a`` and ``b`` differ; attributes named in ``skip``
    are left out wherever they are."""
    out: list[str] = []
    _walk(a, b, type(a).__name__, set(), skip, out)
    return out
