"""``python -m hil.cli``: the ``hil`` command (how ``hil up`` starts its processes)."""

from hil.cli import entry

entry()
