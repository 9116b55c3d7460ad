"""The :class:`ecsv_recon.progress.Progress` protocol drawn as rich progress bars (stderr)."""

from __future__ import annotations

from . import interrupt


class RichProgress:
    """One bar per stage with the running metrics; use as a context manager."""

    def __init__(self, console=None) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = console or Console(stderr=True)
        self.bars = Progress(TextColumn("{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TextColumn("{task.fields[info]}"), console=self.console,
                             transient=False)
        self.task = None
        self.warnings: list[str] = []

    def __enter__(self) -> "RichProgress":
        self.bars.start()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        from ecsv_recon.errors import UserError

        if exc_type is None:
            self.end()
        elif issubclass(exc_type, UserError) and self.task is not None:
            self.bars.remove_task(self.task)  # the error's one line says what stopped it
        self.bars.stop()  # interrupted or crashed: the bar stays where it stopped

    def begin_stage(self, name: str) -> None:
        interrupt.note_start(name, None)  # until the stage's own bar starts

    def start(self, stage: str, total: int | None = None) -> None:
        interrupt.note_start(stage, total)
        if self.task is not None:
            self.end()
        self.task = self.bars.add_task(stage, total=total if total else None, info="")
        if total == 0:
            self.bars.update(self.task, total=1, completed=1)

    def advance(self, n: int = 1, **metrics: float) -> None:
        interrupt.note_advance(n, **metrics)
        if self.task is None:
            return
        info = "  ".join(f"{k.replace('_', ' ')}={v:.4g}" for k, v in metrics.items())
        self.bars.update(self.task, advance=n, info=info)

    def end(self) -> None:
        interrupt.note_end()
        if self.task is None:
            return
        t = self.bars.tasks[-1]
        if t.total is None:
            self.bars.update(self.task, total=max(t.completed, 1), completed=max(t.completed, 1))
        else:
            self.bars.update(self.task, completed=t.total)
        self.task = None

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        self.console.print(f"[yellow]warning:[/] {message}")
