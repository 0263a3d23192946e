"""One registry pattern for every pluggable family (backbones, aggregators, policies, ...).

An entry is a plain function or class registered under a name; its defaults live in its
signature, so a config only names the entry and overrides what it needs (timm's
``register_model``/``create_model`` style).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """A named collection of constructors of one family."""

    def __init__(self, family: str) -> None:
        self.family = family
        self._entries: dict[str, Callable[..., T]] = {}

    def register(self, name: str | None = None) -> Callable[[Callable[..., T]], Callable[..., T]]:
        """Decorator: ``@AGGREGATORS.register("name")`` (or the object's own ``__name__``)."""

        def add(obj: Callable[..., T]) -> Callable[..., T]:
            key = name or obj.__name__
            if key in self._entries:
                raise KeyError(f"{self.family} {key!r} is already registered")
            self._entries[key] = obj
            return obj

        return add

    def get(self, name: str) -> Callable[..., T]:
        try:
            return self._entries[name]
        except KeyError:
            known = ", ".join(sorted(self._entries)) or "none"
            raise KeyError(f"unknown {self.family} {name!r}; known: {known}") from None

    def build(self, name: str, **kwargs: Any) -> T:
        """Construct the entry ``name`` with ``kwargs`` (its signature holds the defaults)."""
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.family!r}, {self.names()})"
