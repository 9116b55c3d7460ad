"""Progress reporting without printing: library code calls a :class:`Progress`; the CLI
passes one that draws bars, Python users get :class:`NullProgress` by default."""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    """Receives progress of a stage: ``start`` once, ``advance`` per item, ``end`` once."""

    def start(self, stage: str, total: int | None = None) -> None: ...

    def advance(self, n: int = 1, **metrics: float) -> None: ...

    def end(self) -> None: ...

    def warn(self, message: str) -> None: ...


class NullProgress:
    """Does nothing; warnings are kept in :attr:`warnings` for the caller to read."""

    def __init__(self) -> None:
        self.warnings: list[str] = []

    def start(self, stage: str, total: int | None = None) -> None:
        pass

    def advance(self, n: int = 1, **metrics: float) -> None:
        pass

    def end(self) -> None:
        pass

    def warn(self, message: str) -> None:
        self.warnings.append(message)
