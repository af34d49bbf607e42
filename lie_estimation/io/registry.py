"""A table of plug-ins by name: what the landmark models, the process models and the cloud field sets register in.

Each registry names its kind (``"landmark model"``, ...) so that an unknown name is an error that says what was
looked for and lists the known names. It lives at the bottom of the layers (here, with the formats) because the
field sets of ``io/`` use it as well as ``sensors/`` and ``filter/``.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

__all__ = ["Registry"]


class Registry:
    """Entries by name, in registration order. A name is registered once (again with the same entry: a no-op)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Any] = {}

    def add(self, name: str, entry: Any) -> Any:
        """Register ``entry`` as ``name``; ValueError if the name is taken by another entry."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} name must be a non-empty string, got {name!r}")
        known = self._entries.get(name)
        if known is not None and known is not entry and known != entry:
            raise ValueError(f"{self.kind} name {name!r} is taken by {getattr(known, '__name__', known)!r}")
        self._entries[name] = entry
        return entry

    def class_decorator(self, name: str, required: Sequence[str]) -> Callable[[type], type]:
        """A class decorator registering the class as ``name`` (and setting its ``name`` attribute) once it has
        every attribute in ``required``; TypeError naming the missing ones otherwise."""
        def register(cls: type) -> type:
            missing = [a for a in required if not hasattr(cls, a)]
            if missing:
                raise TypeError(f"{self.kind} {cls.__name__} lacks {', '.join(missing)}")
            self.add(name, cls)
            cls.name = name  # type: ignore[attr-defined]
            return cls
        return register

    def get(self, name: str) -> Any:
        """The entry registered as ``name``; ValueError naming the known ones otherwise."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(f"unknown {self.kind} {name!r}; known: {', '.join(self.names())}") from None

    def find(self, name: str) -> Any:
        """The entry registered as ``name``, or None."""
        return self._entries.get(name)

    def names(self) -> tuple[str, ...]:
        """The registered names, sorted."""
        return tuple(sorted(self._entries))

    def __iter__(self) -> Iterator[Any]:
        """The entries in registration order."""
        return iter(self._entries.values())
