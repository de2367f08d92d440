"""The bounded cache that keeps compiled programs within a process (montecarlo, tuning)."""

from __future__ import annotations

import pytest

from jaxquad.io.cache import BoundedCache


def test_keeps_the_newest_entries_and_makes_each_once():
    c = BoundedCache(2)
    made = []

    def make(k):
        made.append(k)
        return k * 10

    assert c.get_or_make("a", lambda: make(1)) == 10
    assert c.get_or_make("a", lambda: make(99)) == 10  # a hit does not call make
    c.get_or_make("b", lambda: make(2))
    c["a"] = 11  # reinserting makes "a" the newest
    c.get_or_make("c", lambda: make(3))  # evicts the oldest: "b"
    assert made == [1, 2, 3]
    assert len(c) == 2 and "b" not in c and c["a"] == 11 and c["c"] == 30
    c.clear()
    assert len(c) == 0


def test_rejects_a_size_below_one():
    with pytest.raises(ValueError, match="maxsize"):
        BoundedCache(0)
