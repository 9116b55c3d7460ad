"""Commands of the fuse stage (see the issue tracker)."""

from .main import app  # noqa: F401
