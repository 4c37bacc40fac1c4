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

#: The active-set shortcut's per-solve data, written by each solve before it is read, and its
#: cache of each guess's index arrays (a pure function of the guess).
ACTIVE_SET_SCRATCH = frozenset(("_a", "_kkt", "_edges", "_kkt_norm", "_lower", "_upper",
                                "_target", "_point", "_row_price", "_layouts"))  # fmt: skip


def _walk(a: Any, b: Any, path: str, seen: set[int], skip_names: frozenset[str]) -> list[str]:
    """Where the object graphs ``a`` and ``b`` differ (exact equality, arrays by value)."""
    if a is b:
        return []
    if type(a) is not type(b):
        return [f"{path}: {type(a).__name__} vs {type(b).__name__}"]
    if isinstance(a, np.ndarray):
        same = a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
        return [] if same else [path]
    if isinstance(a, float):
        return [] if a == b or (math.isnan(a) and math.isnan(b)) else [path]
    if isinstance(a, list | tuple | deque):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in _walk(x, y, f"{path}[{i}]", seen, skip_names)]  # fmt: skip
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys"]
        return [d for key in a for d in _walk(a[key], b[key], f"{path}[{key!r}]", seen, skip_names)]
    if type(a).__module__.startswith("rsi_controller") and hasattr(a, "__dict__"):
        if id(a) in seen:
            return []
        seen.add(id(a))
        if isinstance(a, CellModel | MomentumRegressor):
            return []  # Pinocchio's workspace: scratch, the blocks a pure function of q
        # The state's name, not the state; the wall time a solve took.
        skip = {"revision", "_changes", "solve_time_s"} | skip_names
        if isinstance(a, MomentumQp):
            skip |= QP_BUFFERS
        if isinstance(a, ActiveSetSolver):
            skip |= ACTIVE_SET_SCRATCH
        if isinstance(a, Compensator):
            skip.add("_q")  # the model's configuration, both arms written before each use
        return [
            d
            for name in vars(a).keys() - skip
            for d in _walk(getattr(a, name), getattr(b, name), f"{path}.{name}", seen, skip_names)
        ]
    if isinstance(a, Callable):  # type: ignore[arg-type]
        return []  # a log function, a bound method: behaviour, not state
    if type(a).__name__ in CLARABEL_TYPES:
        return []  # the solver's workspace and settings (scratch: refilled before each solve)
    if type(a).__module__.startswith("lxml"):
        return []  # the XML parser of a codec: configured once, no state between packets
    return [] if a == b else [path]


def object_differences(a: Any, b: Any, skip: frozenset[str] = frozenset()) -> list[str]:
    """Paths (``Type.attr[i]...``) where ``a`` and ``b`` differ; attributes named in ``skip``
    are left out wherever they are."""
    return _walk(a, b, type(a).__name__, set(), skip)
