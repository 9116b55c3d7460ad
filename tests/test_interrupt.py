"""Ctrl-C and SIGTERM end a command with 130 / 143 and one line naming the stage and
position, never with status 0 (issue #16).

The cause of the old exit 0: typer turns a KeyboardInterrupt into ``Exit(130)`` and, with
``standalone_mode=False``, *returns* 130; ``main`` dropped the return value.

Each test starts a real ``ecsv-recon`` process in its own process group, waits until it is
inside the stage (a file or a child process it makes there), sends the signal to the whole
group as a terminal's Ctrl-C does, and reads the exit status and stderr.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ecsv_recon_cli.main import main

SMALL = ["--set", "ingest.width=160", "--set", "ingest.height=120", "--set", "export.report=false", "--poses", "gt"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    from ecsv_recon.synth import get_preset, render_sequence

    return render_sequence(tmp_path_factory.mktemp("int") / "seq", get_preset("tiny"), seed=0)


def _start(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "ecsv_recon_cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)


def _wait_for(proc: subprocess.Popen, ready, timeout: float = 240.0) -> None:
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the command ended (rc {proc.returncode}) before it reached the stage: {err[-2000:]}")
        if time.monotonic() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail("the command did not reach the stage in time")
        time.sleep(0.05)


def _interrupt(proc: subprocess.Popen, sig: int = signal.SIGINT) -> tuple[int, str, str, float]:
    t0 = time.monotonic()
    os.killpg(proc.pid, sig)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err, time.monotonic() - t0


def _the_line(err: str) -> str:
    lines = [l for l in err.splitlines() if l.startswith("ecsv-recon:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    return lines[0]


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def test_sigint_during_ttt_of_fuse_exits_130_and_the_rerun_resumes(seq, tmp_path):
    run = tmp_path / "run"
    args = ["fuse", str(seq), "-o", str(run), *SMALL, "--set", "ttt.epochs=12", "--until", "ttt"]
    proc = _start(args)
    _wait_for(proc, lambda: (run / "ttt" / "checkpoint.pt").is_file())  # after TTT's first epoch
    rc, out, err, seconds = _interrupt(proc)
    assert rc == 130, err
    line = _the_line(err)
    assert re.fullmatch(r"ecsv-recon: interrupted by SIGINT in stage 'ttt' at \d+/36 \(epoch \d+\); completed "
                        r"outputs are kept, rerun the same command to resume .*", line), line
    assert seconds < 30
    assert not (run / "stages" / "ttt.json").exists()
    assert (run / "stages" / "depth.json").is_file()
    assert not [p for p in run.rglob("*") if ".tmp" in p.name], "a temporary file was left behind"
    # rerunning the same command resumes and finishes
    again = subprocess.run([sys.executable, "-m", "ecsv_recon_cli", *args], capture_output=True, text=True,
                           timeout=600, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert (run / "stages" / "ttt.json").is_file()
    assert re.search(r"depth\W+cached", again.stdout), again.stdout
    # TTT resumed from its epoch checkpoint: fewer than the 36 steps of 12 epochs were left
    left = [int(m) for m in re.findall(r"^ttt\s.*?\d+/(\d+)", again.stderr, re.M)]
    assert left and left[-1] < 36, again.stderr[-2000:]


def test_sigterm_during_fuse_exits_143(seq, tmp_path):
    run = tmp_path / "run"
    proc = _start(["fuse", str(seq), "-o", str(run), *SMALL, "--set", "ttt.epochs=40", "--until", "ttt"])
    _wait_for(proc, lambda: (run / "ttt" / "checkpoint.pt").is_file())
    rc, out, err, _ = _interrupt(proc, signal.SIGTERM)
    assert rc == 143, err
    line = _the_line(err)
    assert line.startswith("ecsv-recon: interrupted by SIGTERM in stage 'ttt' at "), line


def test_sigint_during_depth_command(seq, tmp_path):
    run = tmp_path / "run"
    proc = _start(["depth", str(seq), "-o", str(run), "--size", "160x120", "--epochs", "40"])
    _wait_for(proc, lambda: (run / "ttt" / "checkpoint.pt").is_file())
    rc, out, err, _ = _interrupt(proc)
    assert rc == 130, err
    line = _the_line(err)
    assert line.startswith("ecsv-recon: interrupted by SIGINT in stage 'ttt' at "), line
    assert "TTT continues from its last epoch checkpoint" in line


def test_sigint_during_orbslam3_poses_kills_the_worker(seq, tmp_path):
    pytest.importorskip("pyorbslam3")
    run = tmp_path / "run"
    proc = _start(["poses", str(seq), "-o", str(run)])
    _wait_for(proc, lambda: bool(_children(proc.pid)))  # the ORB-SLAM3 worker runs
    workers = _children(proc.pid)
    rc, out, err, _ = _interrupt(proc)
    assert rc == 130, err
    line = _the_line(err)
    assert line.startswith("ecsv-recon: interrupted by SIGINT in stage 'orbslam3: "), line
    time.sleep(0.5)
    for pid in workers:  # no orphan left running
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    assert not (run / "poses" / "orbslam3.kitti").exists()


def test_sigint_during_train_backbone(tmp_path):
    out = tmp_path / "net.pt"
    proc = _start(["train-backbone", str(out), "--steps", "3000", "--pairs", "2", "--batch", "1"])
    seen: list[str] = []
    reader = threading.Thread(target=lambda: seen.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    _wait_for(proc, lambda: any(l.startswith("[train-backbone]") for l in seen))
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert time.monotonic() - t0 < 30
    assert proc.returncode == 130, err
    line = _the_line(err)
    assert re.match(r"ecsv-recon: interrupted by SIGINT in stage 'train-backbone' at \d+/3000;", line), line
    assert not out.exists()


def test_keyboard_interrupt_in_process_is_not_success(monkeypatch, tmp_path, capsys):
    """The returned 130 of typer is no longer dropped (in-process, no signal involved)."""
    import ecsv_recon.io.readers as readers

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(readers, "open_sequence", boom)
    with pytest.raises(SystemExit) as exc:
        main(["info", str(tmp_path)])
    assert exc.value.code == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ecsv-recon: interrupted by SIGINT before the first stage started; completed outputs are kept, "
                   "rerun the same command to resume"], err


def test_an_interrupt_before_a_stage_shows_progress_names_that_stage(monkeypatch, tiny_seq, tmp_path, capsys):
    """A signal between the poses stage's end and the flow stage's first bar used to be
    reported as 'after stage poses finished'."""
    import ecsv_recon.pipeline.depth_stages as DS

    def stop(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(DS, "compute_flow", stop)
    with pytest.raises(SystemExit) as exc:
        main(["fuse", str(tiny_seq), "-o", str(tmp_path / "run"), "--poses", "gt", "--epochs", "1"])
    assert exc.value.code == 130
    assert "interrupted by SIGINT in stage 'flow' at its start" in capsys.readouterr().err


def test_handlers_are_put_back_after_an_in_process_call(tmp_path, capsys):
    def mine(signum, frame):
        pass

    old_int, old_term = signal.signal(signal.SIGINT, mine), signal.signal(signal.SIGTERM, mine)
    try:
        with pytest.raises(SystemExit):
            main(["info", str(tmp_path / "missing")])
        assert signal.getsignal(signal.SIGINT) is mine and signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)


def test_sigterm_in_process_gives_143(monkeypatch, tmp_path, capsys):
    """The handler itself: SIGTERM raised inside a command (in this process) ends it with 143."""
    import ecsv_recon.io.readers as readers

    def term(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr(readers, "open_sequence", term)
    t0 = time.monotonic()
    with pytest.raises(SystemExit) as exc:
        main(["info", str(tmp_path)])
    assert exc.value.code == 143 and time.monotonic() - t0 < 4
    assert capsys.readouterr().err.startswith("ecsv-recon: interrupted by SIGTERM before the first stage started;")


SIGNAL_AT = r"""
import os, signal, sys
import ecsv_recon_cli.progress as P
from ecsv_recon_cli.main import main

target = sys.argv[1]
real = P.RichProgress.advance

def advance(self, n=1, **metrics):
    real(self, n, **metrics)
    if self.task is not None and self.bars.tasks[-1].description.split(" ")[0] == target:
        os.kill(os.getpid(), signal.SIGINT)  # a real signal, at the first item of the stage

P.RichProgress.advance = advance
main(sys.argv[2:])
"""


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["ingest", "poses", "flow", "depth", "ttt", "consistency", "fusion", "export"])
def test_sigint_in_every_stage_of_fuse(seq, tmp_path, stage):
    """A SIGINT at the first item of each stage: 130, the line names that stage, no record of
    it; the rerun finishes (rc 0) with every stage before it reused."""
    run = tmp_path / "run"
    args = ["fuse", str(seq), "-o", str(run), *SMALL, "--set", "ttt.epochs=2"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", SIGNAL_AT, stage, *args], capture_output=True, text=True,
                          timeout=600, env=env)
    assert proc.returncode == 130, proc.stderr[-2000:]
    line = _the_line(proc.stderr)
    assert line.startswith(f"ecsv-recon: interrupted by SIGINT in stage '{stage}"), line
    assert not (run / "stages" / f"{stage}.json").exists()
    assert not [p for p in run.rglob("*") if ".tmp" in p.name]
    again = subprocess.run([sys.executable, "-m", "ecsv_recon_cli", *args], capture_output=True, text=True,
                           timeout=600, env=env)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (run / "stages" / f"{stage}.json").is_file()
    order = ["ingest", "poses", "flow", "depth", "ttt", "consistency", "fusion", "export"]
    for before in order[: order.index(stage)]:
        assert re.search(rf"\b{before}\W+cached", again.stdout), (before, again.stdout[-3000:])


def test_a_second_signal_lets_the_clean_up_finish():
    """The first SIGINT raises; a second one while it unwinds does not (raised inside the
    TTT loop's ``finally`` it aborted the process with status 134)."""
    from ecsv_recon_cli import interrupt

    interrupt.install()
    try:
        with pytest.raises(interrupt.Interrupted):
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
            finally:  # the clean-up, hit by the second signal
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
                cleaned = True
        assert cleaned and interrupt.received() == signal.SIGINT
    finally:
        interrupt.uninstall()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_an_interrupt_that_python_swallows_is_raised_again_at_the_next_progress_call():
    """Audit of session 20: a Ctrl-C whose exception was raised inside a weakref callback
    ("Exception ignored in ...") was lost, and the export stage ran on to its end."""
    from ecsv_recon_cli import interrupt

    class RaisesInDel:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)  # the handler runs inside __del__: its raise is ignored
            for _ in range(1000):
                pass

    interrupt.install()
    try:
        obj = RaisesInDel()
        del obj
        assert interrupt.received() == signal.SIGINT
        with pytest.raises(interrupt.Interrupted):
            interrupt.note_advance(1)
        interrupt.note_advance(1)  # once only: the clean-up of that exception may report progress
    finally:
        interrupt.uninstall()
