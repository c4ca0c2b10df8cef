"""EDS files of a scenario's joints (`hil eds`), and the ones shipped for the default arm.

`write_eds(scenario, out)` writes ``jointN.eds`` (N: the node id) for every joint, each the object
dictionary that joint's emulator serves (firmware_emu.od), exported by the `canopen` package. The
files in firmware_emu/eds/ are those of the default arm (the ``paper-robot`` scenario); regenerate
them with ``hil eds --out firmware_emu/eds`` (a test checks that they are current). This module
builds the joints from a scenario, so it belongs to the assembly layer, not to the firmware.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_emu import od as odmod

SHIPPED = Path(odmod.__file__).parent / "eds"
SHIPPED_SCENARIO = "paper-robot"


def joint_dictionaries(s):
    """(node id, object dictionary) of every joint of scenario `s`, as its emulator builds it (an
    asynchronous scheme: RPDO1 event-driven, profile velocity mode)."""
    from hil.config.assemble import arm_codec, make_joint

    codec = arm_codec(s)
    n = len(s.joints.node_ids)
    return [(nid, make_joint(s, i, codec, None, False, np.zeros(n)).od) for i, nid in enumerate(s.joints.node_ids)]


def write_eds(s, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for nid, od in joint_dictionaries(s):
        path = out / f"joint{nid}.eds"
        path.write_text(odmod.eds_text(od).replace("FileName=joint.eds", f"FileName={path.name}"))
        written.append(path)
    return written
