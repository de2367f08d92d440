"""A small bounded cache for compiled programs kept within a process."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class BoundedCache(Generic[V]):
    """A mapping that keeps its `maxsize` most recently inserted entries (the oldest goes first).

    Its values are jitted functions, compiled executables or objects that hold them: each pins
    compiled code and sometimes device buffers, so a long session (a notebook rerunning cells
    with new settings) must not keep every one it ever built.

    Args:
      maxsize: the number of entries kept (>= 1).
    """

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._d: dict[Hashable, V] = {}

    def __contains__(self, key: Hashable) -> bool:
        return key in self._d

    def __getitem__(self, key: Hashable) -> V:
        return self._d[key]

    def __setitem__(self, key: Hashable, value: V) -> None:
        self._d.pop(key, None)
        self._d[key] = value
        while len(self._d) > self.maxsize:
            self._d.pop(next(iter(self._d)))

    def __len__(self) -> int:
        return len(self._d)

    def get_or_make(self, key: Hashable, make: Callable[[], V]) -> V:
        """The entry for `key`, made by `make()` and inserted if there is none."""
        if key not in self._d:
            self[key] = make()
        return self._d[key]

    def clear(self) -> None:
        """Drop every entry."""
        self._d.clear()
