"""One run = one MCAP file: raw CAN frames, decoded channels with units, events, metadata.

``Recorder`` writes it (the hot path only appends; JSON is encoded per flush),
``read_recording`` reads it into numpy arrays (also a file whose writer was
killed), ``repair`` makes such a file valid and indexed again, ``summarize``
describes it, ``candump`` exports/imports the raw frames. See docs/recording.md.
"""

from hicdev.recording.writer import Channel, Recorder

__all__ = ["Channel", "Frames", "Recorder", "Recording", "read_recording", "repair"]

_READER_NAMES = ("Frames", "Recording", "read_recording", "repair")


def __getattr__(name: str):
    # The reader (numpy and the MCAP reader: 0.2 s of imports) loads when first asked for, so the
    # recorder's child process, which only writes, starts without it: a session waits for that start.
    if name in _READER_NAMES:
        from hicdev.recording import reader

        return getattr(reader, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
