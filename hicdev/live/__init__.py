"""Live streams of a running session: the recording's data, also sent while the session runs.

``tee.LiveTee`` stands in front of the recorder (the same calls), takes what the
control loop wrote every ``interval`` of control time and queues it for a
background thread, which hands it to the publishers: ``foxglove.FoxglovePublisher``
(a Foxglove WebSocket server with the recording's topics and JSON schemas) and
``lsl.LslPublisher`` (Lab Streaming Layer outlets). The control loop never waits
for them: a full queue drops the batch and counts it.
"""

from hicdev.live.tee import LiveOptions, LiveTee

__all__ = ["LiveOptions", "LiveTee"]
