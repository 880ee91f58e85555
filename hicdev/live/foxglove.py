"""A Foxglove WebSocket server (foxglove-sdk) with the recording's topics, schemas and JSON.

Every topic of the recording (``/can/frames``, ``/events``, ``/axes``, ``/force``,
``/admittance``, a protocol's channels) is a channel with the same jsonschema
schema and the same JSON text as in the MCAP file (the writer's encoders), so
a Foxglove layout made on a recording works live and back. Message log times
are the wall-clock time the publisher started plus the sample's control time.
The layout hicdev ships: :data:`LAYOUT` (``hicdev/data/foxglove-layout.json``).
"""

from __future__ import annotations

import time
from importlib.resources import files

from hicdev.live.tee import Batch, LiveOptions
from hicdev.recording import schemas
from hicdev.recording.writer import Channel, encode_event, encode_frames

LAYOUT = files("hicdev") / "data" / "foxglove-layout.json"


class FoxglovePublisher:
    def __init__(self, options: LiveOptions = LiveOptions(), name: str = "hicdev"):
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=options.host, port=options.port, context=self.context)
        self.host = options.host
        self.port = self.server.port
        self.t0_ns = time.time_ns()
        self._channels: dict[str, tuple[object, Channel]] = {}
        self._events = self._channel(schemas.EVENTS_TOPIC, "hicdev.Event", schemas.events_schema(),
                                     schemas.channel_metadata("events"))
        self._frames = self._channel(schemas.FRAMES_TOPIC, "hicdev.CanFrames", schemas.frames_schema(),
                                     schemas.channel_metadata("frames"))

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, schema_name: str, schema: bytes, metadata: dict[str, str]):
        fg = self._fg
        return fg.Channel(topic, schema=fg.Schema(name=schema_name, encoding=schemas.SCHEMA_ENCODING, data=schema),
                          message_encoding=schemas.MESSAGE_ENCODING, context=self.context, metadata=metadata)

    def add_channel(self, topic: str, fields: dict[str, str], description: str) -> None:
        ch = self._channel(topic, topic, schemas.channel_schema(topic, fields, description),
                           schemas.channel_metadata("channel", fields, description))
        self._channels[topic] = (ch, Channel(topic, fields, description, 0, 12))

    def publish(self, batch: Batch) -> None:
        t0 = self.t0_ns
        for topic, ts, rows in batch.channels:
            if not ts:
                continue
            ch, encoder = self._channels[topic]
            if not ch.has_sinks():  # no viewer subscribed to this topic: do not encode it
                continue
            log = ch.base.log
            for t, text in zip(ts, encoder._encode(ts, rows)):
                log(text.encode(), t0 + round(t * 1e9))
        for t, kind, fields in batch.events:
            ns, payload = encode_event(t, kind, fields)
            self._events.base.log(payload, t0 + ns)
        if batch.frames and self._frames.has_sinks():
            t_ns, payload = encode_frames(batch.frames)
            self._frames.base.log(payload, t0 + t_ns[0])

    def close(self) -> None:
        self.server.stop()


__all__ = ["LAYOUT", "FoxglovePublisher"]
