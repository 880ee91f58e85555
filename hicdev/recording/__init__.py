"""One run = one MCAP file: raw CAN frames, decoded channels with units, events, metadata.

``Recorder`` writes it (the hot path only appends; JSON is encoded per flush),
``read_recording`` reads it into numpy arrays (also a file whose writer was
killed), ``repair`` makes such a file valid and indexed again, ``summarize``
describes it, ``candump`` exports/imports the raw frames. See docs/recording.md.
"""

from hicdev.recording.reader import Frames, Recording, read_recording, repair
from hicdev.recording.writer import Channel, Recorder

__all__ = ["Channel", "Frames", "Recorder", "Recording", "read_recording", "repair"]
