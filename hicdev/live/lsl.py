"""Lab Streaming Layer outlets (pylsl, with the liblsl its wheel ships) for a running session.

One outlet per recorded channel, its numeric fields (state fields such as
statuswords are left out) as ``double64`` channels at the loop's rate, and one
``Markers`` outlet (``hicdev.events``, irregular rate, one string channel) with
each event as its JSON text (``{"kind": ..., ...}``, the recording's /events
message). Stream metadata follows the XDF meta-data conventions
(github.com/sccn/xdf/wiki/Meta-Data): ``desc/channels/channel`` with ``label``,
``unit`` and ``type`` per channel, plus ``desc/acquisition`` (manufacturer,
model) and the hicdev topic and description.

Times: LSL time stamps (``local_clock()``) of when control time 0 was, plus the
sample's control time. In a real-time run that is the time the sample was taken;
in lockstep the session runs faster than the wall clock and so do the stamps.
"""

from __future__ import annotations

from hicdev.live.tee import Batch
from hicdev.recording.writer import encode_event

#: Stream types (XDF conventions' content types where one fits) by topic.
STREAM_TYPES = {"/force": "Force", "/axes": "MoCap", "/admittance": "Control", "/emg": "EMG"}
#: Channel types by unit.
CHANNEL_TYPES = {"m": "Position", "m/s": "Velocity", "m/s^2": "Acceleration", "N": "Force", "N m": "Torque",
                 "rad": "Angle", "V": "EMG", "uV": "EMG", "mV": "EMG"}
EVENTS_STREAM = "hicdev.events"


def stream_name(topic: str) -> str:
    return "hicdev." + topic.strip("/").replace("/", ".")


class LslPublisher:
    def __init__(self, rate_hz: float, source: str = "hicdev"):
        import pylsl

        self._lsl = pylsl
        self.rate_hz = rate_hz
        self.source = source
        self.t0 = pylsl.local_clock()
        self._outlets: dict[str, tuple[object, list[int]]] = {}
        info = pylsl.StreamInfo(EVENTS_STREAM, "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string,
                                f"{source}/events")
        self._describe(info, "/events", "run events, each as its JSON text", [("event", "", "Marker")])
        self._events = pylsl.StreamOutlet(info)

    def _describe(self, info, topic: str, description: str, channels: list[tuple[str, str, str]]) -> None:
        desc = info.desc()
        desc.append_child_value("hicdev_topic", topic)
        desc.append_child_value("description", description)
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "hicdev")
        acq.append_child_value("model", self.source)
        chans = desc.append_child("channels")
        for label, unit, kind in channels:
            ch = chans.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", kind)

    def add_channel(self, topic: str, fields: dict[str, str], description: str) -> None:
        lsl = self._lsl
        numeric = [(i, f, u) for i, (f, u) in enumerate(fields.items()) if u]
        if not numeric:
            return
        info = lsl.StreamInfo(stream_name(topic), STREAM_TYPES.get(topic, "hicdev"), len(numeric), self.rate_hz,
                              lsl.cf_double64, f"{self.source}{topic}")
        self._describe(info, topic, description, [(f, u, CHANNEL_TYPES.get(u, "Misc")) for _, f, u in numeric])
        self._outlets[topic] = (lsl.StreamOutlet(info), [i for i, _, _ in numeric])

    def publish(self, batch: Batch) -> None:
        t0 = self.t0
        for topic, ts, rows in batch.channels:
            entry = self._outlets.get(topic)
            if entry is None or not ts:
                continue
            outlet, idx = entry
            samples = [[_num(r[i]) for i in idx] for r in rows]
            outlet.push_chunk(samples, [t0 + t for t in ts])
        for t, kind, fields in batch.events:
            _, payload = encode_event(t, kind, fields)
            self._events.push_sample([payload.decode()], t0 + t)

    def close(self) -> None:
        self._outlets.clear()
        self._events = None


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


__all__ = ["CHANNEL_TYPES", "EVENTS_STREAM", "LslPublisher", "STREAM_TYPES", "stream_name"]
