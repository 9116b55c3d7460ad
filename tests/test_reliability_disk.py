"""``fuse`` into a read-only location or onto a full disk: one-line error, exit 2, and the
previous complete outputs left intact."""

from __future__ import annotations

import hashlib
import subprocess

import pytest

from ecsv_recon_cli.main import main

ARGS = ["--poses", "gt", "--no-ttt", "--set", "depth.backend=sgbm", "--set", "export.report=false"]


def _mount(path, options):
    path.mkdir(parents=True, exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    return path


def _fuse_error(args, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err, err
    return err.strip().splitlines()[-1]


def test_read_only_output(tiny_seq, tmp_path, capsys):
    ro = _mount(tmp_path / "ro", "size=1m,ro")
    try:
        line = _fuse_error(["fuse", str(tiny_seq), "-o", str(ro / "run"), *ARGS], capsys)
        assert ("not writable" in line or "Read-only file system" in line) and str(ro / "run") in line
    finally:
        subprocess.run(["umount", str(ro)], check=False)


def test_full_disk_keeps_previous_outputs(tiny_seq, tmp_path, capsys):
    disk = _mount(tmp_path / "disk", "size=24m")
    try:
        run = disk / "run"
        main(["fuse", str(tiny_seq), "-o", str(run), *ARGS])
        capsys.readouterr()
        mesh = (run / "mesh.ply").read_bytes()
        record = (run / "stages" / "fusion.json").read_bytes()
        free = subprocess.run(["df", "--output=avail", "-B1", str(disk)], capture_output=True, text=True)
        avail = int(free.stdout.split()[-1])
        with open(disk / "ballast", "wb") as fh:  # fill the disk up to the last few kB
            fh.write(b"\0" * max(avail - 16384, 0))
        line = _fuse_error(["fuse", str(tiny_seq), "-o", str(run), *ARGS, "--force", "fusion",
                            "--set", "fusion.voxel_size=0.01"], capsys)
        assert "no space left on device" in line
        # the interrupted stage left no completion record that claims the new result
        assert hashlib.sha256((run / "mesh.ply").read_bytes()).digest() == hashlib.sha256(mesh).digest()
        assert not (run / "stages" / "fusion.json").exists() or (run / "stages" / "fusion.json").read_bytes() == record
        assert not [p for p in run.rglob("*") if ".tmp" in p.name and not p.name.startswith(".")]
    finally:
        subprocess.run(["umount", str(disk)], check=False)
