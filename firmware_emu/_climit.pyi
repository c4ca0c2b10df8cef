"""Types of the compiled limit crossing (firmware_emu/_climit.c)."""

def limit_crossing(t0: float, q0: float, v0: float, target: float, accel: float, now: float, lower: float,
                   upper: float) -> float: ...
