"""How hicdev's real-time threads ask Linux for the CPU without root: a short fair-scheduler slice.

Under Linux's EEVDF scheduler (6.6 and later) a thread that wakes waits for
the thread running on its core to use up its slice (the default, about 1.4 ms
on a 2-CPU machine here, grows with the log of the CPU count), unless the
waking thread asks for a shorter slice: since 6.12 ``sched_setattr`` takes a
``sched_runtime`` for SCHED_OTHER threads (0.1 to 100 ms), a thread with a
short slice gets an earlier virtual deadline and preempts the running one on
wake-up (the scheduler feature PREEMPT_SHORT). Any user may set it; it gives no
more CPU, only earlier. Measured (bench/bench_cycle_phases.py under
``perf sched``, docs/real-time.md): the controller woke for its deadline behind
the niced recorder and other processes by up to a slice.

SCHED_FIFO (root) outranks all of this; see hicdev.controllers.loop.
"""

from __future__ import annotations

import ctypes
import os
import platform
import struct
import sys
from dataclasses import dataclass

MIN_SLICE_NS = 100_000  # the kernel's lower bound for sched_runtime of a SCHED_OTHER thread

# struct sched_attr (include/uapi/linux/sched/types.h), version 1: 56 bytes
_ATTR = struct.Struct("IIQiIQQQII")
SCHED_FLAG_RESET_ON_FORK = 0x01  # include/uapi/linux/sched.h
FAIR_POLICIES = (getattr(os, "SCHED_OTHER", 0), getattr(os, "SCHED_BATCH", 3), getattr(os, "SCHED_IDLE", 5))
_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}  # sched_setattr, sched_getattr


def _syscall(number: int, *args) -> int:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(number, *args) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return 0


def slice_ns(tid: int = 0) -> int | None:
    """The fair-scheduler slice of thread ``tid`` (0: the calling one) in ns; None where unknown."""
    nums = _SYSCALLS.get(platform.machine())
    if nums is None:
        return None
    buf = ctypes.create_string_buffer(_ATTR.size)
    try:
        _syscall(nums[1], tid, buf, _ATTR.size, 0)
    except OSError:
        return None
    return _ATTR.unpack(buf.raw)[5]


def _policy() -> int:
    """The calling thread's policy, without the reset-on-fork flag."""
    return os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)


def _setattr(policy: int, priority: int, runtime_ns: int, reset_on_fork: bool) -> bool:
    nums = _SYSCALLS.get(platform.machine())
    if nums is None:
        return False
    nice = os.getpriority(os.PRIO_PROCESS, 0) if policy in FAIR_POLICIES else 0
    attr = _ATTR.pack(_ATTR.size, policy, SCHED_FLAG_RESET_ON_FORK if reset_on_fork else 0, nice, priority,
                      runtime_ns, 0, 0, 0, 0)
    try:
        _syscall(nums[0], 0, ctypes.create_string_buffer(attr, _ATTR.size), 0)
    except OSError:
        return False
    return True


def short_slice(ns: int = MIN_SLICE_NS) -> bool:
    """Give the calling thread a fair slice of ``ns``; what it starts later gets the kernel's default.

    Keeps the thread's policy (SCHED_OTHER) and nice value, and sets the
    reset-on-fork flag: a thread or process started afterwards (the recorder,
    the next session's emulators) does not inherit the short slice, and would
    otherwise preempt the controller as readily as it preempts them (measured:
    a niced recorder with the inherited slice cost the second real-time session
    in one process ~20 late cycles a second). Returns whether the kernel holds
    the slice afterwards (False on another OS or machine, on a kernel before
    6.12, or for a thread that is not SCHED_OTHER).
    """
    if _SYSCALLS.get(platform.machine()) is None or _policy() != os.SCHED_OTHER:
        return False
    return _setattr(os.SCHED_OTHER, 0, ns, reset_on_fork=True) and slice_ns() == ns


@dataclass(frozen=True)
class ThreadScheduling:
    """What a thread had before a real-time run changed it: policy (with its flags), priority, slice."""

    policy: int
    priority: int
    slice_ns: int | None


def current() -> ThreadScheduling | None:
    """The calling thread's scheduling; None where the OS does not say (no sched_getscheduler)."""
    if not hasattr(os, "sched_getscheduler"):
        return None
    return ThreadScheduling(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, slice_ns())


def restore(before: ThreadScheduling | None) -> bool:
    """Put the calling thread's scheduling back as ``current()`` found it; whether it could (never raises).

    Only a privileged thread may clear the reset-on-fork flag that the real-time
    run set (sched(7)); an ordinary user keeps the flag, which changes nothing
    for the thread itself, and gets its policy, priority and slice back.
    """
    if before is None:
        return True
    flag = getattr(os, "SCHED_RESET_ON_FORK", 0)
    policy = before.policy & ~flag
    runtime = before.slice_ns if policy in FAIR_POLICIES and before.slice_ns else 0
    if _setattr(policy, before.priority, runtime, bool(before.policy & flag)):
        return True
    if _setattr(policy, before.priority, runtime, True):
        return True
    try:  # no sched_setattr here: the policy at least
        os.sched_setscheduler(0, policy | flag, os.sched_param(before.priority))
        return True
    except (AttributeError, OSError):
        return False


def cpu_plan(setting: int | str) -> tuple[int | None, set[int]]:
    """Where a real-time session runs: (the control thread's CPU, its helper processes' CPUs).

    ``setting`` is the rig file's ``control_cpu``: "auto" puts the control thread
    on the last CPU this process may use and the session's helpers (emulator
    process, recorder, live view) on the others, when it may use two or more;
    an int names the control thread's CPU; "none" leaves placement to the
    kernel: (None, set()). Measured (bench/bench_cycle_phases.py [--unplaced],
    docs/real-time.md): the emulator process, woken by a SYNC on the
    controller's core, took that core from the controller mid-cycle.
    """
    if setting == "none" or not hasattr(os, "sched_getaffinity"):
        return None, set()
    allowed = os.sched_getaffinity(0)
    if setting == "auto":
        if len(allowed) < 2:
            return None, set()
        control = max(allowed)
    else:
        if setting not in allowed:
            raise ValueError(f"control_cpu = {setting}: this process may run on CPUs {sorted(allowed)} only")
        control = int(setting)
    return control, allowed - {control}


def confine(pid: int, cpus: set[int]) -> bool:
    """Every thread of process ``pid`` onto ``cpus`` (new threads inherit it); False if it is gone."""
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return False
    for tid in tids:
        try:
            os.sched_setaffinity(int(tid), cpus)
        except OSError:
            pass  # a thread that ended meanwhile; the others are still placed
    return True


_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30  # include/uapi/linux/prctl.h


def timer_slack_ns(ns: int | None = None) -> int | None:
    """The calling thread's timer slack in ns (how late the kernel may end its sleeps, 50 us by
    default); with ``ns``, set it first. None where unknown (another OS)."""
    if not sys.platform.startswith("linux"):
        return None
    libc = ctypes.CDLL(None, use_errno=True)
    if ns is not None and libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        return None
    value = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if value < 0 else value
