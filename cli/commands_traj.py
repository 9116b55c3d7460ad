"""Commands of the trajectory evaluator."""

from .main import app  # noqa: F401
