"""Shared fixtures: a wire (bus + emulator host) over each transport.

``wire`` is parametrised over transports, so a protocol test runs the real
driver against the real emulator on each:

- ``lockstep``: the hicdev lockstep hub (same thread, deterministic);
- ``virtual``: python-can's virtual bus with the emulator on its own thread;
- ``socketcan``: kernel SocketCAN on vcan0 (``make test-vcan`` runs these in a
  VM; elsewhere they are skipped, saying why).
"""

from __future__ import annotations

import os
import socket
import uuid

import pytest
from hypothesis import HealthCheck, settings

from hicdev.emulators.node import LockstepHost, ThreadedHost
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort

VCAN = os.environ.get("HICDEV_VCAN", "vcan0")

# Hypothesis profiles for the fuzz tests (tests/test_fuzz_*.py). "ci" (the default, what `make test`
# runs) is derandomised: the same examples on every run and machine, so a failure reproduces with the
# same command, and no example database; 200 examples per test keep all fuzz tests together near 60 s
# of `make test` on the 2-core development machine. "fuzz" (`make fuzz`) draws new random examples,
# 25x as many (about an hour);
# a failure prints its seed (--hypothesis-seed) and the @reproduce_failure blob.
# No deadline in either: a loaded machine must not fail a test by being slow.
_FUZZ_COMMON = dict(deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", max_examples=200, derandomize=True, database=None, **_FUZZ_COMMON)
settings.register_profile("fuzz", max_examples=5000, database=None, **_FUZZ_COMMON)
settings.register_profile("dev", max_examples=20, **_FUZZ_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_report_header(config):
    return f"hypothesis profile: {settings.get_current_profile_name()} " \
           f"({settings.default.max_examples} examples per fuzz test)"


def vcan_available(name: str = VCAN) -> str | None:
    """None if SocketCAN interface ``name`` can be used, else the reason it cannot."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel has no SocketCAN ({exc}); make test-vcan runs these in a VM"
    try:
        s.bind((name,))
    except OSError as exc:
        return f"{name} is not up ({exc}); make test-vcan creates it in a VM"
    finally:
        s.close()
    return None


class Wire:
    """One bus under test: open controller ports and serve simulations on it."""

    def __init__(self, kind: str):
        self.kind = kind
        if kind == "socketcan":
            self.url = f"socketcan:{VCAN}"
        else:
            self.url = f"virtual:test-{uuid.uuid4().hex[:8]}"
        self.lockstep = kind == "lockstep"
        self._closers = []
        # Wall-clock slack: qemu TCG runs Python ~16x slower.
        self.slack = float(os.environ.get("HICDEV_TIME_SLACK", "1"))

    def bus(self):
        bus = open_bus(self.url, lockstep=self.lockstep)
        self._closers.append(bus.shutdown)
        return bus

    def port(self, clock=None) -> CanPort:
        return CanPort(self.bus(), clock=clock)

    def serve(self, sim):
        bus = open_bus(self.url, lockstep=self.lockstep)
        if self.lockstep:
            host = LockstepHost(bus, sim)
        else:
            host = ThreadedHost(bus, sim).start()
        self._closers.append(host.close)
        return host

    def close(self):
        for close in reversed(self._closers):
            try:
                close()
            except Exception:
                pass


@pytest.fixture(params=["lockstep", "virtual", pytest.param("socketcan", marks=pytest.mark.vcan)])
def wire(request):
    if request.param == "socketcan":
        reason = vcan_available()
        if reason:
            pytest.skip(reason)
    w = Wire(request.param)
    yield w
    w.close()


@pytest.fixture(params=[False, True], ids=["emulator-here", "emulator-process"])
def emulator_placement(request):
    """Run a test with the emulated rig in this process (the lockstep hub), then in its own process.

    The safety tests use it (issue 17): every stop must also hold when the emulator is a
    separate process on a socket pair, as it is by default in real time.
    """
    import rigtools

    rigtools.PLACEMENT["process"] = request.param
    try:
        yield request.param
    finally:
        rigtools.PLACEMENT["process"] = False
