"""Commands of the stereo backbone (training, zero-shot evaluation)."""

from .main import app  # noqa: F401
