"""The participant display for every protocol and rig (docs/display.md).

``WristDisplay`` (chapter 5: arc, cursor, clean dot or noisy cloud, RMSE, cue,
EMG calibration target) and ``AxesDisplay`` (linear axes: workspace box, cart,
goals, reference path) draw :mod:`scene` frames through a renderer: the
headless Pillow raster (default, for tests and pictures), a pyglet window
per monitor (:mod:`hicdev.display.window`, the ``display`` extra), or
``RecordOnlyRenderer`` (lockstep: the frames' contents recorded, no pixels).
"""

from hicdev.display.display import AxesDisplay, FrameRecord, RecordOnlyRenderer, WristDisplay, trial_rmse

__all__ = ["AxesDisplay", "FrameRecord", "RecordOnlyRenderer", "WristDisplay", "trial_rmse"]
