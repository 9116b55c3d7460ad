"""The Ray engine of :func:`ecsv_recon.batch.run_batch`: a local instance or an existing
cluster, one task per clip (``max_calls=1``: a fresh worker process each), resources
declared per task, results collected as they finish.
"""

from __future__ import annotations

import os
import re
import signal
import threading
from collections.abc import Callable

from .batch_clip import ClipResult, counts_so_far, failed_stage, run_clip
from .config import Config
from .errors import ConfigError
from .progress import Progress

# -- Ray -----------------------------------------------------------------------------------


RAY_MISSING = ("the ray engine needs Ray, which is not installed: pip install 'ecsv-recon[ray]' "
               "(or run the clips one after another with the local engine)")


class RayMissingError(ConfigError):
    """``engine='ray'`` but the ``ray`` package cannot be imported."""


def import_ray():
    """The ``ray`` module; :class:`RayMissingError` (one line) when it is not installed."""
    try:
        import ray
    except ImportError:
        raise RayMissingError(RAY_MISSING) from None
    return ray


def _ray_clip(source: str, run_dir: str, cfg: Config, device: str | None, threads: int) -> ClipResult:
    """The Ray task: one clip in its own worker process, torch on ``threads`` threads."""
    import torch

    torch.set_num_threads(max(1, threads))
    return run_clip(source, run_dir, cfg, device)


def _local_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def start_ray(ray, address: str | None, num_cpus: int | None) -> bool:
    """Connect to ``address`` or start a local instance; True when this call started it.

    ``ray.init`` replaces the SIGTERM handler with one that exits with status 15; the
    caller's handler is put back (the CLI's turns SIGTERM into exit 143 and one line).
    """
    import logging

    if ray.is_initialized():
        return False
    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.getsignal(signal.SIGTERM) if main_thread else None
    kw = {"log_to_driver": False, "logging_level": logging.WARNING, "configure_logging": True}
    try:
        if address:
            ray.init(address=address, **kw)
        else:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no telemetry from an instance we start
            # "local": a new instance even when `ray start` left a cluster on this machine
            ray.init(address="local", num_cpus=num_cpus or _local_cpus(), include_dashboard=False, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at '{address}'" if address else "a local Ray instance"
        raise ConfigError(f"cannot connect to {where}: {' '.join(str(exc).split())}", "address") from None
    except BaseException:  # interrupted while starting: stop what was started
        if ray.is_initialized() or not address:
            try:
                ray.shutdown()
            except Exception:  # noqa: BLE001, S110 - nothing left to stop
                pass
        raise
    finally:
        if main_thread and old is not None:
            signal.signal(signal.SIGTERM, old)
    return True


def _check_fits(ray, cpus: float, gpus: float, local: bool, progress: Progress) -> None:
    """A task no node can ever run would wait forever: an error on a local instance (ours, or
    the caller's), a warning on a cluster (an autoscaler may still add such a node)."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if any(n.get("CPU", 0) >= cpus and n.get("GPU", 0) >= gpus for n in nodes):
        return
    have = ", ".join(f"{n.get('CPU', 0):g} CPUs / {n.get('GPU', 0):g} GPUs" for n in nodes) or "no alive node"
    msg = f"no Ray node has {cpus:g} CPUs and {gpus:g} GPUs for one clip (nodes: {have})"
    if local:
        raise ConfigError(msg, "cpus_per_clip" if not gpus else "gpus_per_clip")
    progress.warn(msg + "; the tasks wait until such a node joins")


def run_on_ray(jobs, cfg, address, cpus, gpus, device, num_cpus, progress: Progress,
                finished: Callable[[ClipResult], None], cancelled) -> None:
    ray = import_ray()
    started = start_ray(ray, address, num_cpus)
    pending: dict = {}
    try:
        _check_fits(ray, cpus, gpus, not address, progress)
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_calls=1, max_retries=0)(_ray_clip)
        threads = max(1, int(cpus))
        progress.start("batch", len(jobs))
        pending = {task.remote(str(src), str(run_dir), cfg, device, threads): (src, run_dir) for src, run_dir in jobs}
        while pending:
            if cancelled is not None and cancelled():
                raise KeyboardInterrupt
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in done:
                src, run_dir = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - the worker died (crash, OOM kill, node lost)
                    res = ClipResult(run_dir.name, str(src), str(run_dir), "failed",
                                     stage=failed_stage(run_dir, cfg), error=_ray_error(exc))
                    res.frames, res.frames_posed = counts_so_far(run_dir)  # as a failure in the worker has
                finished(res)
    finally:
        for ref in pending:  # interrupted: stop the clips still running (their finished stages are kept)
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001, S110 - the cluster may already be going down
                pass
        if started:
            try:
                ray.shutdown()
            except Exception:  # noqa: BLE001, S110 - nothing left to stop
                pass


def _ray_error(exc: BaseException) -> str:
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", str(exc))  # Ray colours its worker names
    first = next((line for line in text.splitlines() if line.strip()), type(exc).__name__)
    return f"Ray task failed ({type(exc).__name__}): {first.strip()}"
