"""The control thread's short fair-scheduler slice (hicdev/scheduling.py): asked for, and held, without root."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hicdev.scheduling import MIN_SLICE_NS


def kernel_has_custom_slices() -> bool:
    """Linux 6.12 added sched_runtime for SCHED_OTHER threads (sched_setattr)."""
    if not sys.platform.startswith("linux"):
        return False
    major, minor = (int(x) for x in os.uname().release.split(".")[:2])
    return (major, minor) >= (6, 12)


needs_custom_slices = pytest.mark.skipif(
    not kernel_has_custom_slices(), reason="needs Linux >= 6.12 (custom EEVDF slices); the CI machine has it, and "
    "elsewhere short_slice() returns False and the clock says 'fair'")


def in_child(code: str) -> str:
    """Run ``code`` in a fresh interpreter (the slice would stay on this test process's thread otherwise)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          timeout=60).stdout.strip()


@needs_custom_slices
def test_the_real_time_clock_gives_its_thread_a_short_slice_and_says_so():
    # A clean start whatever this test process's thread got from earlier tests (a child inherits it):
    # SCHED_OTHER with a 2 ms slice.
    out = in_child("import os\n"
                   "from hicdev.scheduling import short_slice, slice_ns\n"
                   "from hicdev.controllers.loop import RealTimeClock\n"
                   "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
                   "assert short_slice(2_000_000)\n"
                   "before = slice_ns()\n"
                   "c = RealTimeClock(0.001)\n"
                   "c.start()\n"
                   "c.wait(0)\n"
                   "print(before, slice_ns(), c.stats()['scheduling'])")
    before, after, scheduling = out.split(" ", 2)
    assert int(before) == 2_000_000 and int(after) == MIN_SLICE_NS
    assert scheduling == "fair, 0.1 ms slice"


def test_a_thread_under_sched_fifo_keeps_it_and_gets_no_slice():
    """short_slice() only changes a SCHED_OTHER thread; it reports False for any other policy."""
    out = in_child("import os\n"
                   "from hicdev.scheduling import short_slice\n"
                   "os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))\n"
                   "print(short_slice(), os.sched_getscheduler(0) == os.SCHED_BATCH)")
    assert out == "False True"


@needs_custom_slices
def test_the_clock_gives_back_the_threads_scheduling_and_nothing_it_starts_inherits_the_short_slice():
    """Found by bench_realtime: the second real-time run in one process started its recorder with the first
    run's 0.1 ms slice (inherited), and the niced recorder then preempted the controller on every wake-up."""
    out = in_child("import os, subprocess, sys, threading\n"
                   "from hicdev.scheduling import short_slice, slice_ns, timer_slack_ns\n"
                   "from hicdev.controllers.loop import RealTimeClock\n"
                   "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
                   "assert short_slice(3_000_000) and timer_slack_ns(50_000) == 50_000\n"
                   "c = RealTimeClock(0.001)\n"
                   "c.start()\n"
                   "c.wait(0)\n"
                   "during = slice_ns()\n"
                   "child = subprocess.run([sys.executable, '-c', 'from hicdev.scheduling import slice_ns; "
                   "print(slice_ns())'], capture_output=True, text=True).stdout.strip()\n"
                   "got = []\n"
                   "t = threading.Thread(target=lambda: got.append(slice_ns()))\n"
                   "t.start(); t.join()\n"
                   "slack = timer_slack_ns()\n"
                   "c.stop()\n"
                   "print(during, child, got[0], slice_ns(), sys.getswitchinterval(), slack, timer_slack_ns())")
    during, child, thread, after, interval, slack_during, slack_after = out.split()
    assert int(during) == MIN_SLICE_NS
    assert int(child) != MIN_SLICE_NS and int(thread) != MIN_SLICE_NS  # the kernel's default (1.4 ms here)
    assert int(after) == 3_000_000 and float(interval) == 0.005
    # the sleep's timer slack: 1 us during the run (measured: sleep p99 70 -> 20-28 us late), 50 us again after
    assert int(slack_during) == 1000 and int(slack_after) == 50_000


@needs_custom_slices
def test_a_second_real_time_session_in_one_process_starts_its_recorder_without_the_short_slice():
    out = in_child("import os, tempfile\n"
                   "from hicdev.config import load_rig\n"
                   "from hicdev.scheduling import slice_ns\n"
                   "from hicdev.session import run_admittance\n"
                   "cfg = load_rig('rigs/linear-axes.toml')\n"
                   "seen = []\n"
                   "def status(sess):\n"
                   "    seen.append(slice_ns(sess._file_recorder._proc.pid))\n"
                   "for i in range(2):\n"
                   "    run_admittance(cfg, 0.3, lockstep=False, seed=1, out=os.path.join(tempfile.mkdtemp(), "
                   "'r.mcap'), status=status)\n"
                   "print(*seen)")
    first, second = (int(x) for x in out.split())
    assert second == first  # not the controller's MIN_SLICE_NS of the run before


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="placement needs 2 CPUs; the CI machine has 2")
def test_a_real_time_session_runs_its_control_thread_on_the_last_cpu_and_its_helpers_on_the_others():
    """Found by bench_cycle_phases --pin: the emulator process, woken by a SYNC on the controller's core,
    took it from the controller mid-cycle (p99 period error 33-90 us unplaced, 0.1 us placed)."""
    out = in_child("import json, os, tempfile\n"
                   "from hicdev.config import load_rig\n"
                   "from hicdev.session import run_admittance\n"
                   "cfg = load_rig('rigs/linear-axes.toml')\n"
                   "seen = {}\n"
                   "def status(sess):\n"
                   "    def cycle(t):\n"
                   "        if not seen:\n"
                   "            seen['control'] = sorted(os.sched_getaffinity(0))\n"
                   "            seen['helpers'] = [sorted(os.sched_getaffinity(int(tid))) for pid in sess.helper_pids()\n"
                   "                               for tid in os.listdir(f'/proc/{pid}/task')]\n"
                   "            seen['n_helpers'] = len(sess.helper_pids())\n"
                   "            seen['scheduling'] = sess.clock.scheduling\n"
                   "    return cycle\n"
                   "before = sorted(os.sched_getaffinity(0))\n"
                   "sess = run_admittance(cfg, 0.2, lockstep=False, seed=1, out=os.path.join(tempfile.mkdtemp(), "
                   "'r.mcap'), status=status)\n"
                   "seen['before'], seen['after'] = before, sorted(os.sched_getaffinity(0))\n"
                   "print(json.dumps(seen))")
    import json

    seen = json.loads(out)
    cpus = seen["before"]
    assert seen["control"] == [cpus[-1]] and seen["scheduling"].endswith(f"CPU {cpus[-1]}")
    assert seen["n_helpers"] == 2  # the emulator process and the recorder
    assert seen["helpers"] and all(h == cpus[:-1] for h in seen["helpers"])
    assert seen["after"] == cpus


def test_control_cpu_none_leaves_placement_to_the_kernel_and_a_cpu_it_may_not_use_is_refused():
    from hicdev.config import ConfigError, load_rig
    from hicdev.scheduling import cpu_plan
    from hicdev.session import Session

    assert cpu_plan("none") == (None, set())
    cfg = load_rig("rigs/linear-axes.toml")
    bad = cfg.model_copy(update={"rig": cfg.rig.model_copy(update={"control_cpu": 4096})})
    with pytest.raises(ConfigError, match=r"rig.control_cpu = 4096: this process may run on CPUs \["):
        Session(bad, lockstep=False, seed=1)
    Session(bad, lockstep=True, seed=1).close()  # lockstep does not place anything: no error


@pytest.mark.skipif(not kernel_has_custom_slices() or os.geteuid() != 0,
                    reason="drops to an ordinary user from root (CI runs as root); needs Linux >= 6.12")
def test_an_ordinary_user_gets_the_threads_slice_back_although_only_root_may_clear_reset_on_fork():
    """Review: restore() asked to clear SCHED_RESET_ON_FORK, which needs CAP_SYS_NICE, and silently failed:
    the thread kept the run's 0.1 ms slice."""
    out = in_child("import os\n"
                   "from hicdev.scheduling import slice_ns\n"
                   "from hicdev.controllers.loop import RealTimeClock\n"
                   "os.setgid(65534); os.setuid(65534)  # after the imports: the interpreter may live under /root\n"
                   "before = slice_ns()\n"
                   "c = RealTimeClock(0.001)\n"
                   "c.start(); c.wait(0)\n"
                   "during = slice_ns()\n"
                   "c.stop()\n"
                   "print(before, during, slice_ns())")
    before, during, after = (int(x) for x in out.split())
    assert during == MIN_SLICE_NS and before != MIN_SLICE_NS and after == before


def test_a_start_that_fails_half_way_gives_back_what_it_had_changed():
    """Review: the timer slack was set before the CPU mask, and a CPU the thread may not use raised
    with the slack (and, on a second start, the saved state) lost."""
    out = in_child("import sys\n"
                   "from hicdev.scheduling import timer_slack_ns\n"
                   "from hicdev.controllers.loop import RealTimeClock\n"
                   "timer_slack_ns(50_000)\n"
                   "c = RealTimeClock(0.001, cpu=4095)\n"
                   "try:\n"
                   "    c.start()\n"
                   "except OSError:\n"
                   "    print('refused', timer_slack_ns(), sys.getswitchinterval())\n")
    assert out == "refused 50000 0.005"
