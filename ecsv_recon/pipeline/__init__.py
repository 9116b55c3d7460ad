"""The end-to-end pipeline: ingest -> poses -> flow -> initial depth -> TTT -> consistency
-> fusion -> export/report, resumable in a run directory (see ``docs/pipeline.md``)."""

from .artifacts import STAGES
from .rundir import RunDir
from .runner import RunSummary, StageReport, run_pipeline
from .ttt_stage import TTTEngine

__all__ = ["RunDir", "RunSummary", "StageReport", "TTTEngine", "run_pipeline", "STAGES"]
