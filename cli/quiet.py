"""Keep third-party noise off the terminal while a command runs.

Two kinds of noise reached the user before our one-line error:

- Python warnings of libraries (numpy's ``RuntimeWarning: overflow encountered`` on a
  calibration with a huge number, ...). The library code of ecsv-recon reports through
  :class:`ecsv_recon.progress.Progress` and raises :class:`ecsv_recon.errors.UserError`,
  never through :mod:`warnings`, so every Python warning here is a third party's: they
  are dropped (``--debug`` shows them).
- C libraries writing to file descriptor 2 directly (libpng's ``libpng error: PNG input
  buffer is incomplete`` from a truncated PNG, libjpeg's ``Corrupt JPEG data``, OpenCV's
  own log lines). While the command runs, fd 2 points to a scratch file and Python's
  ``sys.stderr`` (our messages, the progress bars) to a duplicate of the real stderr.
  The decoders' failures themselves become :class:`~ecsv_recon.errors.InputError`\\ s
  naming the file. If the command ends with an unexpected exception (a bug, shown with
  its traceback), the captured text is replayed so that nothing is lost for debugging.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import warnings


def _stderr_is_fd2() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        return False


@contextlib.contextmanager
def quiet_third_party(enabled: bool = True):
    """Drop Python warnings and divert C-level writes to fd 2 for the duration."""
    if not enabled:
        yield
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            saved_fd = os.dup(2)
        except OSError:  # no fd 2 at all (daemonised): nothing to protect
            yield
            return
        sink = tempfile.TemporaryFile(prefix="ecsv-recon-stderr-")
        swap_sys = _stderr_is_fd2()
        old_stderr = sys.stderr
        sys.stderr.flush() if sys.stderr is not None else None
        os.dup2(sink.fileno(), 2)
        if swap_sys:
            sys.stderr = os.fdopen(os.dup(saved_fd), "w", buffering=1, encoding=old_stderr.encoding,
                                   errors="backslashreplace")
        failed = False
        try:
            yield
        except BaseException as exc:
            from ecsv_recon.errors import UserError

            failed = not isinstance(exc, (UserError, KeyboardInterrupt, SystemExit))
            raise
        finally:
            if swap_sys:
                sys.stderr.flush()
                sys.stderr.close()
                sys.stderr = old_stderr
            os.dup2(saved_fd, 2)
            os.close(saved_fd)
            if failed:  # a bug: give whoever debugs it everything the libraries said
                sink.seek(0)
                text = sink.read().decode("utf-8", "replace")
                if text.strip() and sys.stderr is not None:
                    sys.stderr.write(text)
                    sys.stderr.flush()
            sink.close()
