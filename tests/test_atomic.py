"""Atomic outputs: a failure, a full disk or a kill never leaves a half-written file."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.errors import OutputError
from ecsv_recon.io.atomic import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text


def _mount_tmpfs(path: Path, options: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True).returncode == 0


@pytest.fixture()
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    if not _mount_tmpfs(mnt, "size=256k"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


def test_replaces_only_on_success(tmp_path):
    target = tmp_path / "out" / "a.txt"
    atomic_write_text(target, "first")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as fh:
            fh.write("partial")
            raise RuntimeError("crash while writing")
    assert target.read_text() == "first"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]  # no temp left behind


def test_temp_name_keeps_suffix_for_format_sniffing_writers(tmp_path):
    with atomic_path(tmp_path / "depth.npy") as tmp:
        assert tmp.suffix == ".npy" and tmp.name.startswith(".")
        np.save(tmp, np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "depth.npy"), np.arange(3))


def test_full_disk_gives_clear_error_and_keeps_previous_output(small_disk):
    target = small_disk / "mesh.bin"
    atomic_write_bytes(target, b"complete old result")
    with pytest.raises(OutputError, match="no space left on device") as exc:
        atomic_write_bytes(target, os.urandom(1 << 20))
    assert "mesh.bin" in str(exc.value)
    assert target.read_bytes() == b"complete old result"
    assert [p.name for p in small_disk.iterdir()] == ["mesh.bin"]


def test_read_only_location(tmp_path):
    mnt = tmp_path / "ro"
    if not _mount_tmpfs(mnt, "size=64k,ro"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        with pytest.raises(OutputError, match="not writable"):
            atomic_write_text(mnt / "x.txt", "x")
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_sigkill_mid_write_leaves_no_final_file(tmp_path):
    target = tmp_path / "big.bin"
    script = (
        "import sys, time\n"
        "from ecsv_recon.io.atomic import atomic_open\n"
        f"with atomic_open({str(target)!r}, 'wb') as fh:\n"
        "    print('writing', flush=True)\n"
        "    while True:\n"
        "        fh.write(b'x' * 65536); fh.flush(); time.sleep(0.01)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "writing"
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not target.exists()
    leftovers = list(tmp_path.iterdir())
    assert all(p.name.startswith(".big.") and ".tmp" in p.name for p in leftovers)


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_written_file_has_the_mode_of_a_plain_open(tmp_path, umask, mode):
    """Not the 0600 of the temporary file: a render farm or a web server must read the outputs."""
    target = tmp_path / "out.txt"
    code = (f"import os; os.umask({umask}); from ecsv_recon.io.atomic import atomic_write_text; "
            f"atomic_write_text({str(target)!r}, 'x')")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    assert stat.S_IMODE(target.stat().st_mode) == mode


def test_a_full_disk_that_torch_reports_as_runtime_error_is_one_line(tmp_path, monkeypatch):
    """torch.save on a full disk raises RuntimeError ("unexpected pos"), not OSError."""
    import ecsv_recon.io.atomic as atomic

    monkeypatch.setattr(atomic, "_disk_full", lambda folder, margin=1 << 20: True)
    with pytest.raises(OutputError, match="no space left on device"):
        with atomic_path(tmp_path / "w.pt") as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("[enforce fail at inline_container.cc:672] unexpected pos 64 vs 0")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(atomic, "_disk_full", lambda folder, margin=1 << 20: False)
    with pytest.raises(RuntimeError, match="unexpected pos"):  # not a full disk: the error as it is
        with atomic_path(tmp_path / "w.pt"):
            raise RuntimeError("unexpected pos")


def test_a_second_writer_of_a_run_folder_is_refused(tmp_path):
    from ecsv_recon.pipeline.rundir import RunDir

    run = RunDir(tmp_path / "run", "clip")
    with run.lock():
        with pytest.raises(OutputError, match=r"in use by another ecsv-recon process \(pid \d+\)"):
            with RunDir(tmp_path / "run", "clip").lock():
                pass
    with RunDir(tmp_path / "run", "clip").lock():  # released when the holder is done
        pass
