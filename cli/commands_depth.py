"""Commands of the depth stage (see the issue tracker)."""

from .main import app  # noqa: F401
