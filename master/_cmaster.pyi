"""Types of the master's compiled run-phase frames (master/_cmaster.c); MasterNode._compiled_frames makes
it and documents its arguments."""

import can

class Fast:
    def __init__(self, **arguments: object) -> None: ...
    def frame(self, node: object, now: float, frame: can.Message) -> list[can.Message] | None: ...

def new_message(type: type[can.Message], arbitration_id: int, data: bytes | bytearray, is_extended_id: bool,
                channel: object) -> can.Message: ...
