"""Commands of the poses stage (see the issue tracker)."""

from .main import app  # noqa: F401
