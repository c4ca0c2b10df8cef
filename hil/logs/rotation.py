"""`.mcap` in python-can's size-rotating logger (`python -m can.logger --file_size N -f x.mcap`).

A module of its own, importing only python-can, so that both the `hil` interface (hil.live.canbus)
and the log module (hil.logs.mcaplog) can make the registration without importing each other.
"""

from __future__ import annotations

import can


def allow_mcap_rotation() -> None:
    """python-can's SizedRotatingLogger takes only the file suffixes of its own list, checked before
    any writer plugin is loaded; add ``.mcap`` (whose writer, hil.logs.mcaplog.McapCanWriter, is a
    SizedMessageWriter). Called when the `hil` interface or hil.logs.mcaplog is imported: with ``-i hil``,
    `python -m can.logger -s N -f x.mcap` rotates; with another interface, a program must import
    hil.logs.mcaplog first."""
    formats = getattr(can.SizedRotatingLogger, "_supported_formats", None)
    if isinstance(formats, set):
        formats.add(".mcap")
