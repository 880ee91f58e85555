"""A study on Dask: one task per (grid point, seed), locally or on a cluster by address.

:func:`run_study` skips the tasks whose ``result.json`` is done with the same key
(resume), connects before anything is submitted (a scheduler that does not answer
is a one-line error), submits the rest, shows done / running / failed, and
returns every task's record in study order; a failed task does not stop the others.
The study folder must be one the client and every worker see at the same path.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from hicdev.config import ConfigError

from .spec import Study, TaskSpec
from .task import TOPIC, read_result, run_task

CONNECT_TIMEOUT_S = 10.0


def default_workers() -> int:
    """One worker process per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def task_dir(out: Path, spec: TaskSpec) -> Path:
    return out / "tasks" / spec.point.id / f"seed{spec.seed}"


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None):
    """A Client of an existing scheduler (by address) or of a LocalCluster of ``workers`` processes."""
    import logging

    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)  # our own progress line says what happens
    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"--scheduler: {scheduler}: no Dask scheduler answered within "
                              f"{CONNECT_TIMEOUT_S:.0f} s ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or default_workers()
    # one thread per worker: a lockstep session is one Python thread, the GIL allows no more
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        yield client


class Progress:
    """done / running / failed on one line (rewritten on a terminal, one line per change otherwise)."""

    def __init__(self, name: str, total: int, skipped: int, stream: TextIO | None):
        self.name, self.total, self.skipped, self.stream = name, total, skipped, stream
        self.done = self.failed = 0
        self.running: set[str] = set()
        self.t0 = time.perf_counter()
        self.lock = threading.Lock()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.last = ""
        self.wall = 0.0  # from the first submission to the last result

    def event(self, msg) -> None:
        _, data = msg if isinstance(msg, tuple) else (None, msg)
        if isinstance(data, dict) and data.get("study") == self.name and data.get("state") == "running":
            with self.lock:
                self.running.add(data["task"])
                self.show()

    def finished(self, task_id: str, ok: bool) -> None:
        with self.lock:
            self.running.discard(task_id)
            if ok:
                self.done += 1
            else:
                self.failed += 1
            self.show()

    def line(self) -> str:
        waiting = self.total - self.done - self.failed - len(self.running)
        return (f"study {self.name}: {self.done + self.skipped}/{self.total + self.skipped} done "
                f"({self.skipped} from before), {len(self.running)} running, {self.failed} failed, "
                f"{waiting} waiting [{time.perf_counter() - self.t0:.0f} s]")

    def show(self) -> None:
        if self.stream is None:
            return
        text = self.line()
        if self.tty:
            self.stream.write("\r" + text.ljust(len(self.last)))
        elif text.split(" [")[0] != self.last.split(" [")[0]:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.last = text

    def close(self) -> None:
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class StudyRun:
    records: list[dict]         # every task, in study order (only the finished ones if interrupted)
    ran: int                    # tasks run now
    skipped: int                # finished before (resume)
    wall_s: float               # from the first submission to the last result
    interrupted: bool = False   # Ctrl-C: the tasks not finished are left for the next run


def finished_before(study: Study, out: Path) -> dict[str, dict]:
    """Tasks whose folder holds a done result with the task's key: a re-run skips them."""
    done = {}
    for spec in study.tasks:
        rec = read_result(task_dir(out, spec))
        if rec is not None and rec.get("status") == "done" and rec.get("key") == spec.key:
            # a folder copied from another study with the same key is this task's result
            done[spec.id] = {**rec, "id": spec.id, "point": spec.point.label or spec.point.id}
    return done


def run_study(study: Study, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
              stream: TextIO | None = sys.stderr) -> StudyRun:
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    before = finished_before(study, out)
    # seed-major: a study stopped early has the first seeds of every grid point, not all of the first point
    todo = sorted((s for s in study.tasks if s.id not in before), key=lambda s: s.point.seeds.index(s.seed))
    records: dict[str, dict] = dict(before)
    progress = Progress(study.name, len(todo), len(before), stream)
    wall, interrupted = 0.0, False
    if todo:
        try:
            interrupted = _run_tasks(study, out, todo, records, progress, workers, scheduler)
        except KeyboardInterrupt:  # while the cluster starts or closes
            interrupted = True
        if interrupted:
            # A task whose worker wrote its done result just before Ctrl-C, before its future was
            # collected here, is finished: the next run would skip it, so the results include it.
            for task_id, rec in finished_before(study, out).items():
                records.setdefault(task_id, rec)
        wall = progress.wall
    else:
        progress.show()
        progress.close()
    ran = sum(1 for s in todo if s.id in records)
    return StudyRun([records[s.id] for s in study.tasks if s.id in records], ran, len(before), wall, interrupted)


def _run_tasks(study: Study, out: Path, todo: list[TaskSpec], records: dict, progress: Progress,
               workers: int | None, scheduler: str | None) -> bool:
    """Run ``todo`` on Dask, filling ``records``; True if Ctrl-C stopped it."""
    from distributed import as_completed

    interrupted = False
    with dask_client(workers, scheduler or study.file.study.scheduler) as client:
        client.subscribe_topic(TOPIC, progress.event)
        run_id = uuid.uuid4().hex[:8]
        progress.show()
        w0 = time.perf_counter()
        queue = list(todo)
        futures: dict = {}
        done_futures = as_completed()

        def submit_next() -> None:
            spec = queue.pop(0)
            fut = client.submit(run_task, spec, str(task_dir(out, spec)), pure=False, retries=0,
                                key=f"{study.name}:{spec.id}:{run_id}")
            futures[fut] = spec
            done_futures.add(fut)

        try:
            # As many tasks in flight as the cluster has threads, the next one when one ends: each
            # idle worker takes the next task in study order (Dask's own placement of many
            # independent tasks sent at once left a worker idle with 8 queued on the other).
            client.wait_for_workers(1)
            while queue and len(futures) < _threads(client):
                submit_next()
            for fut in done_futures:
                spec = futures.pop(fut)
                if fut.status == "finished":
                    records[spec.id] = fut.result()
                    progress.finished(spec.id, True)
                else:
                    records[spec.id] = _failure(spec, out, fut.exception())
                    progress.finished(spec.id, False)
                fut.release()
                while queue and len(futures) < _threads(client):
                    submit_next()
        except KeyboardInterrupt:
            interrupted = True
            client.cancel(list(futures))
        finally:
            progress.wall = time.perf_counter() - w0
            client.unsubscribe_topic(TOPIC)
            progress.close()
    return interrupted


def _threads(client) -> int:
    """Worker threads of the cluster now (a cluster may grow while the study runs)."""
    return max(1, sum(client.nthreads().values()))


def _failure(spec: TaskSpec, out: Path, exc: BaseException | None) -> dict:
    """The failed task's record: the one it wrote, or (a worker that died) one made here."""
    rec = read_result(task_dir(out, spec))
    if rec is not None and rec.get("status") == "failed" and rec.get("key") == spec.key:
        return rec
    log = task_dir(out, spec) / "log.txt"
    return {"id": spec.id, "point": spec.point.label or spec.point.id, "seed": spec.seed,
            "params": spec.point.params, "status": "failed", "key": spec.key, "result": None,
            "error": f"{type(exc).__name__}: {exc}", "log": str(log), "wall_s": {}}
