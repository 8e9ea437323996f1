"""``DataViews``: numpy views of an ``MjData``'s fields, made once per data object and reused.

Each access of an ``MjData`` field through MuJoCo's Python bindings costs about 0.06 µs (the
bindings keep the field's array), and a row of it, such as ``site_xpos[i]``, is a new view each
time. The filter's compiled paths read five such arrays per call; kept, they cost about 0.15 µs
instead of 0.45 µs, some 4 % of the call. A view stays valid for the life of its data: MuJoCo never
moves an ``MjData``'s arrays (``mj_resetData``, ``mj_setState`` and ``mj_step`` write into them).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Any

import mujoco

# data objects whose views are kept at once: the env's data and the filter's scratch data, with
# room to spare
_CACHED = 4


class DataViews:
    """The views ``make(data)`` of the last few ``MjData`` objects met, by identity; the last
    one met is checked first (one ``is``).

    A view does not keep its data alive (its base is MuJoCo's capsule, not the ``MjData``), so a
    view is used only while its data is: the last data met is held by a strong reference, the
    others by weak ones (a dead one's views are never used, and an ``id`` reused by a new object
    is told apart). At most one ``MjData`` is kept alive by this cache. Pickles and copies with
    ``make`` and nothing cached (a copy's data objects are other objects)."""

    __slots__ = ("_cache", "_data", "_views", "make")

    def __init__(self, make: Callable[[mujoco.MjData], Any]) -> None:
        self.make = make
        self._data: mujoco.MjData | None = None  # the last data met, and its views
        self._views: Any = None
        self._cache: dict[int, tuple[weakref.ref[mujoco.MjData], Any]] = {}

    def __call__(self, data: mujoco.MjData) -> Any:
        """``make(data)``, made at the first call for this data object and kept."""
        if data is self._data:
            return self._views
        entry = self._cache.get(id(data))
        if entry is None or entry[0]() is not data:
            if len(self._cache) >= _CACHED:
                self._cache.clear()
            entry = (weakref.ref(data), self.make(data))
            self._cache[id(data)] = entry
        self._data, self._views = data, entry[1]
        return self._views

    def __reduce__(self) -> tuple[type[DataViews], tuple[Callable[[mujoco.MjData], Any]]]:
        return (type(self), (self.make,))
