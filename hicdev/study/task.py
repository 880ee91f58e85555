"""One study task on a worker: its sessions in lockstep, then the analysis; files in its own folder.

The task folder holds ``NAME.mcap`` per protocol, ``log.txt`` and, last,
``result.json`` (written by rename, so it exists only whole). A result with
status ``done`` and the task's key is what a re-run skips. A task that raises
leaves its log (with the traceback) and a ``failed`` result, then raises, so the
scheduler reports it and the other tasks go on.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import socket
import time
import traceback
from pathlib import Path

from .spec import TaskSpec

RESULT = "result.json"
LOG = "log.txt"
TOPIC = "hicdev-study"


class TaskFailed(RuntimeError):
    """A task's session or analysis failed; the message names the task and points at its log."""


def read_result(task_dir: Path) -> dict | None:
    try:
        return json.loads((task_dir / RESULT).read_text())
    except (OSError, ValueError):
        return None


def write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True))
    os.replace(tmp, path)


def _announce(spec: TaskSpec, state: str) -> None:
    """Tell the client a task is running (progress); nothing outside a Dask worker."""
    try:
        from distributed import get_worker

        get_worker().log_event(TOPIC, {"study": spec.study, "task": spec.id, "state": state})
    except (ImportError, ValueError):
        pass


def _record(spec: TaskSpec, status: str, **extra) -> dict:
    return {"id": spec.id, "point": spec.point.label or spec.point.id, "seed": spec.seed,
            "params": spec.point.params, "status": status, "key": spec.key,
            "worker": f"{socket.gethostname()}:{os.getpid()}", **extra}


def run_task(spec: TaskSpec, task_dir: str) -> dict:
    """Run the task's protocols with its seed, then its analysis; returns (and writes) its result record."""
    from hicdev.experiment.engine import format_summary, run_protocol
    from hicdev.study.analyses import ANALYSES

    d = Path(task_dir)
    d.mkdir(parents=True, exist_ok=True)
    for old in d.iterdir():  # what a killed run left: nothing of it is reused
        if old.is_file():
            old.unlink()
    _announce(spec, "running")
    handler = logging.FileHandler(d / LOG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log = logging.getLogger(f"hicdev.study.{spec.study}")
    log.setLevel(logging.INFO)
    log.addHandler(handler)
    started, cpu0 = time.time(), time.process_time()
    walls: dict[str, float] = {}
    try:
        log.info("task %s of study %s on %s pid %d: seed %d, params %s", spec.id, spec.study, socket.gethostname(),
                 os.getpid(), spec.seed, json.dumps(spec.point.params))
        recordings = {}
        for name, proto in spec.protocols.items():
            out = d / f"{name}.mcap"
            w0 = time.perf_counter()
            run = run_protocol(proto, spec.rig, lockstep=True, seed=spec.seed, out=out,
                               command=f"hicdev study {spec.study} task {spec.id}", background_recorder=False,
                               metadata={"study": {"name": spec.study, "task": spec.id, "key": spec.key,
                                                   "params": json.dumps(spec.point.params)}})
            walls[name] = time.perf_counter() - w0
            for line in format_summary(run, spec.rig.source, proto.source):
                log.info("%s: %s", name, line)
            if not run.completed:
                stop = run.session.safety.stop
                why = f"safety stop at t = {stop.time:.3f} s: {stop.cause}: {stop.message}" if stop else "stopped"
                raise TaskFailed(f"{name}: the session did not complete ({run.app.summary()['remaining']} "
                                 f"trials remaining): {why}")
            recordings[name] = out
        w0 = time.perf_counter()
        result = ANALYSES[spec.analysis].run(recordings)
        walls["analysis"] = time.perf_counter() - w0
        log.info("analysis %s: %.2f s", spec.analysis, walls["analysis"])
    except BaseException as exc:
        log.error("task failed: %s: %s\n%s", type(exc).__name__, exc, traceback.format_exc())
        rec = _record(spec, "failed", result=None, error=f"{type(exc).__name__}: {exc}", log=str(d / LOG),
                      wall_s=walls, started=started, finished=time.time())
        write_json(d / RESULT, rec)
        raise TaskFailed(f"task {spec.id}: {type(exc).__name__}: {exc} (log: {d / LOG})") from None
    finally:
        log.removeHandler(handler)
        handler.close()
    rec = _record(spec, "done", result=result, wall_s=walls, started=started, finished=time.time(),
                  cpu_s=time.process_time() - cpu0,
                  recordings={k: str(v) for k, v in recordings.items()},
                  bytes_written=sum(p.stat().st_size for p in recordings.values()),
                  worker_peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    write_json(d / RESULT, rec)
    return rec
