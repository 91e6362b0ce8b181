"""Seeing a run: plots written with every run, the live view, videos, Rerun recordings.

=============  ================================================================================
shapes.py      what is drawn, as arrays (segments, ±2σ bands, ellipses, links); no matplotlib
drawing.py     matplotlib primitives of the static map plot
scene.py       the frame shared by the live view and the videos (map panel + telemetry)
plots.py       the PNG plots of every results folder
playback.py    rate, pause and single-step control shared by all observers; terminal keys
observers.py   the observer interface and the chain the CLI passes as ``on_step``
view.py        the live view (a window, or off-screen snapshots without a display)
video.py       MP4 / GIF videos, whole or nothing
rerun_log.py   Rerun .rrd recordings
=============  ================================================================================

Nothing in this package is imported by the filter; matplotlib, imageio and rerun are imported
only by the observer or plot that needs them.
"""
