"""MCAP log write and read throughput, and bytes per frame.

    .venv/bin/python benchmarks/bench_mcap.py

Writes a realistic mix of arm-bus frames (commands and state answers) and sensor frames, with and
without the DBC-decoded channels, and reads the log back. Median of 5. Asserts nothing.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from hil.core.protocol import ArmCodec, SensorCodec
from hil.logs.mcaplog import McapLog, read_log

N = 30_000


def make_frames():
    arm, sensor = ArmCodec(range(1, 8)), SensorCodec()
    out = []
    for i in range(N):
        k = i % 3
        if k == 0:
            msg, bus = arm.command(i % 7, 0x0F, 0.3 * ((i % 101) / 101 - 0.5)), "arm"
        elif k == 1:
            msg, bus = arm.state(i % 7, 0x0627, 0.5 + i * 1e-5, 0.01 * (i % 17)), "arm"
        else:
            msg, bus = sensor.force(0.0, 0.0, 20 + (i % 13) * 0.1, i), "sensor"
        msg.timestamp = 1.8e9 + i * 3e-4
        out.append((bus, msg))
    return out, {"arm": arm.db, "sensor": sensor.db}


def main() -> None:
    frames, dbs = make_frames()
    with tempfile.TemporaryDirectory() as tmp:
        for label, databases in (("raw + decoded signals", dbs), ("raw frames only", None)):
            walls, size = [], 0
            for k in range(5):
                path = Path(tmp) / f"{k}.mcap"
                t0 = time.perf_counter()
                log = McapLog(path, {"bench": "1"}, databases)
                for bus, msg in frames:
                    log.frame(msg, bus)
                log.close()
                walls.append(time.perf_counter() - t0)
                size = path.stat().st_size
            wall = statistics.median(walls)
            t0 = time.perf_counter()
            back = read_log(path)
            read_wall = time.perf_counter() - t0
            print(f"{label:22s}: write {N / wall:8.0f} frames/s, {size / N:5.1f} bytes/frame (zstd), "
                  f"read {len(back.frames) / read_wall:8.0f} frames/s")


if __name__ == "__main__":
    main()
