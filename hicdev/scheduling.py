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

MIN_SLICE_NS = 100_000  # the kernel's lower bound for sched_runtime of a SCHED_OTHER thread

# struct sched_attr (include/uapi/linux/sched/types.h), version 1: 56 bytes
_ATTR = struct.Struct("IIQiIQQQII")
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


def short_slice(ns: int = MIN_SLICE_NS) -> bool:
    """Give the calling thread (and threads and processes it starts later) a fair slice of ``ns``.

    Keeps the thread's policy (SCHED_OTHER) and nice value. Returns whether
    the kernel holds the slice afterwards (False on another OS or machine, on
    a kernel before 6.12, or for a thread that is not SCHED_OTHER).
    """
    nums = _SYSCALLS.get(platform.machine())
    if nums is None or os.sched_getscheduler(0) != os.SCHED_OTHER:
        return False
    attr = _ATTR.pack(_ATTR.size, os.SCHED_OTHER, 0, os.getpriority(os.PRIO_PROCESS, 0), 0, ns, 0, 0, 0, 0)
    try:
        _syscall(nums[0], 0, ctypes.create_string_buffer(attr, _ATTR.size), 0)
    except OSError:
        return False
    return slice_ns() == ns
