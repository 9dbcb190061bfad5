"""What the op families' plans share (torch only, no Warp).

A family's plan is a frozen dataclass of ints and bools: every choice of a call that follows from its sizes, device
and options, decided once per key (a bounded cache, never keyed on tensor values) and handed to the registered ops
as a tuple of ints. Tests and benchmarks run a variant by passing another plan, or by an override block, which
every plan made inside it on that thread takes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading

from ._checks import bounded_cache


def plan_args(plan) -> tuple:
    """A plan's fields as the registered ops take them: ints, in order (made once per plan object: plans are
    frozen, so the tuple is kept beside the fields, outside the dataclass's own ones)."""
    args = plan.__dict__.get("_args")
    if args is None:
        args = plan.__dict__["_args"] = tuple(int(getattr(plan, f.name)) for f in dataclasses.fields(plan))
    return args


class Plans:
    """The plans of one dataclass type ``cls``, made by ``make(*key)`` once per key, with the fields of any
    :meth:`override` block open on the calling thread."""

    def __init__(self, cls, make):
        self.cls, self._make = cls, make
        self._cache: dict = {}
        self._from_args: dict = {}
        self._local = threading.local()
        self._names = frozenset(f.name for f in dataclasses.fields(cls))
        self._bools = tuple(f.type in ("bool", bool) for f in dataclasses.fields(cls))

    def get(self, *key):
        """The plan of ``key`` (made on first use)."""
        fields = getattr(self._local, "fields", ())
        return bounded_cache(self._cache, (key, fields), lambda: self._build(key, fields))

    def _build(self, key, fields):
        plan = self._make(*key)
        return dataclasses.replace(plan, **dict(fields)) if fields else plan

    def from_args(self, args):
        """The plan of :func:`plan_args`' ints (made once per distinct tuple)."""
        key = tuple(int(a) for a in args)
        return bounded_cache(self._from_args, key, lambda: self.cls(*(
            bool(v) if is_bool else v for is_bool, v in zip(self._bools, key))))

    @contextlib.contextmanager
    def override(self, **fields):
        """Within the block, every plan made on this thread takes ``fields`` (names of the plan's attributes)
        instead of its own choices; nested blocks add to the outer ones' fields."""
        unknown = sorted(set(fields) - self._names)
        if unknown:
            raise ValueError(f"unknown {self.cls.__name__} fields {unknown}; they are {sorted(self._names)}")
        outer = getattr(self._local, "fields", ())
        self._local.fields = tuple(sorted({**dict(outer), **fields}.items()))
        try:
            yield
        finally:
            self._local.fields = outer


def check_whole(plan, name: str, lo: int, hi: int) -> None:
    """``plan.<name>`` must be an integer (not a bool) in ``[lo, hi]``: ``ValueError`` naming it otherwise."""
    v = getattr(plan, name)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{type(plan).__name__}.{name} must be an integer in [{lo}, {hi}], got {v!r}")


def check_flags(plan, *names: str) -> None:
    """Each ``plan.<name>`` must be a bool: ``ValueError`` naming it otherwise."""
    for name in names:
        if not isinstance(getattr(plan, name), bool):
            raise ValueError(f"{type(plan).__name__}.{name} must be a bool, got {getattr(plan, name)!r}")
