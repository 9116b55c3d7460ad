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


class WarningRecorder:
    """A :class:`Progress` that passes everything on to ``inner`` and also keeps the warnings
    given since the last :meth:`take` (a stage's, so that a reused stage can repeat them)."""

    def __init__(self, inner: Progress) -> None:
        self.inner = inner
        self._since: list[str] = []

    def start(self, stage: str, total: int | None = None) -> None:
        self.inner.start(stage, total)

    def advance(self, n: int = 1, **metrics: float) -> None:
        self.inner.advance(n, **metrics)

    def end(self) -> None:
        self.inner.end()

    def warn(self, message: str) -> None:
        self._since.append(message)
        self.inner.warn(message)

    def begin_stage(self, name: str) -> None:
        """A pipeline stage starts (before its first bar): passed on where ``inner`` has
        ``begin_stage`` (the CLI's, so an interrupt names the stage that was running)."""
        hook = getattr(self.inner, "begin_stage", None)
        if hook is not None:
            hook(name)

    @property
    def warnings(self) -> list[str]:
        """The inner progress's kept warnings (:class:`NullProgress` and the CLI's keep them)."""
        return getattr(self.inner, "warnings", [])

    def take(self) -> list[str]:
        """The warnings since the last call."""
        out, self._since = self._since, []
        return out
