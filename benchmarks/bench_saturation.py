"""The emulated bus near and above the wire's capacity: what it delivers, how late, at what CPU.

    .venv/bin/python benchmarks/bench_saturation.py                       # the default grid (~4 min)
    .venv/bin/python benchmarks/bench_saturation.py --bitrates 1000000 --loads 0.96 --clients 8 --duration 10

For every point (bit rate, offered load, receivers) one `hil bus` process runs; two senders (each
its own process and python-can `Bus(interface="hil")`, transmit only: a filter no frame passes)
offer 8-byte standard frames at half the offered rate each, paced on CLOCK_MONOTONIC (when behind,
back to back), identifiers 0x100-0x1FF so that arbitration has work;
the receivers (one process, one python-can Bus each) count what reaches them. Offered load 1.0 is
the wire's capacity for exactly these frames (their mean bit-stuffed length, `hil.core.timing.frame_bits`,
interframe space included): above it the senders' frames must queue.

Every process is up before the senders' common start (else the point is marked not valid). Per
point: frames sent, delivered (per receiver, the minimum), lost (sent but not delivered to some
receiver 0.5 s after the senders stopped, when the receivers read what is left), the bus's timing error (end-of-frame delivery against
the timing model: p50/p99/max from its statistics), the bus load it reports, and the CPU of the bus
process (% of one core over the run). A sender whose frames the bus cannot take in time (its transmit queue full, hil.live.busserver.TX_QUEUE)
waits in `send`, and after 50 ms it times out (`CanOperationError`), as with python-can's hardware
interfaces: counted as `send_timeouts`.
Reports figures; asserts nothing. Uses a private socket directory.

Side by side with other trees (each with its own .venv from its ./setup-venv.sh), every point run
with each in turn, three times:

    .venv/bin/python benchmarks/bench_saturation.py --bitrates 1000000 --loads 0.96,1.05 --clients 8 \\
        --trees base=../base-584ad70,before=../ccore-premain,compiled=. --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def mean_frame_bits(count: int = 2048) -> float:
    """Mean exact length of the frames the senders send (the same sequence as SENDER's)."""
    import can

    from hil.core.timing import frame_bits

    total = 0
    for k in range(2):
        for sent in range(count // 2):
            ident = 0x100 + (sent * 7 + k) % 0x100
            total += frame_bits(can.Message(arbitration_id=ident, data=bytes([sent & 0xFF] * 8), is_extended_id=False))
    return total / count


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


SENDER = r"""
import sys, time, can
channel, rate, duration, offset = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
# transmit only: a filter no frame of the benchmark passes (a sender that never reads would have the
# bus queue every frame for it)
bus = can.Bus(interface="hil", channel=channel, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": False}])
print("ready", flush=True)
start = float(sys.stdin.readline())  # the common start, once every process is up
sent = timeouts = 0
period = 1.0 / rate
while time.monotonic() < start:
    time.sleep(0.001)
t_next = start
end = start + duration
while True:
    now = time.monotonic()
    if now >= end:
        break
    if now < t_next:
        time.sleep(min(t_next - now, 0.002))
        continue
    ident = 0x100 + (sent * 7 + offset) % 0x100
    try:
        bus.send(can.Message(arbitration_id=ident, data=bytes([sent & 0xFF] * 8), is_extended_id=False), timeout=0.05)
        sent += 1
    except can.CanOperationError:
        timeouts += 1  # its transmit queue full for 50 ms: the frame is not sent
    t_next += period
bus.shutdown()
print(sent, timeouts)
"""

RECEIVERS = r"""
import select, sys, can
channel, count = sys.argv[1], int(sys.argv[2])
buses = [can.Bus(interface="hil", channel=channel) for _ in range(count)]
print("ready", flush=True)
got = [0] * count
by_fd = {bus.fileno(): i for i, bus in enumerate(buses)}
stdin = sys.stdin.fileno()
while True:
    ready, _, _ = select.select([stdin, *by_fd], [], [], 1.0)
    if stdin in ready:  # told to stop (its stdin closed): what has reached it is read, then counted
        break
    for fd in ready:
        i = by_fd[fd]
        while buses[i].recv(0) is not None:
            got[i] += 1
for i, bus in enumerate(buses):
    while bus.recv(0.2) is not None:
        got[i] += 1
    bus.shutdown()
print(" ".join(map(str, got)))
"""


def run_point(bitrate: int, load: float, clients: int, duration: float, workdir: Path, python: str = sys.executable,
              margin: float = 6.0, root: Path | None = None) -> dict:
    """One point; `python`: the interpreter whose bus, senders and receivers run, in `root` (the tree
    they import: `python -m` and `-c` put the working directory first on the path)."""
    env = {**os.environ, "CANARM_HIL_DIR": str(workdir)}
    channel = f"sat{bitrate // 1000}-{int(load * 100)}-{clients}"
    stats = workdir / f"{channel}.json"
    stats.unlink(missing_ok=True)
    # the senders' common start: every process has `margin` s to come up (imports on a loaded machine)
    start = time.monotonic() + margin
    bus = subprocess.Popen([python, "-m", "hil.cli", "bus", "--channel", channel, "--bitrate", str(bitrate),
                            "--stats", str(stats), "--priority", "realtime",
                            "--window", repr(start), repr(start + duration)], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=root)
    sock = workdir / f"{channel}.sock"
    deadline = time.monotonic() + 30
    while not sock.exists():
        if time.monotonic() > deadline or bus.poll() is not None:
            raise RuntimeError(f"the bus did not start: {bus.stdout.read() if bus.stdout else ''}")
        time.sleep(0.05)
    receivers = subprocess.Popen([python, "-c", RECEIVERS, channel, str(clients)], env=env, stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, cwd=root)
    rate = load * bitrate / mean_frame_bits()
    senders = [subprocess.Popen([python, "-c", SENDER, channel, str(rate / 2), str(duration), str(k)], env=env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=root) for k in range(2)]
    assert receivers.stdout is not None and receivers.stdout.readline().strip() == "ready"
    for s in senders:
        assert s.stdout is not None and s.stdout.readline().strip() == "ready"
    late = time.monotonic() > start - 0.2
    if late:  # (the bus's statistics window is set): say so rather than report a point that is not one
        print(f"# {channel}: the processes took more than {margin:g} s to come up; this point is not valid",
              flush=True)
    for s in senders:
        assert s.stdin is not None
        s.stdin.write(f"{start!r}\n")
        s.stdin.flush()
    while time.monotonic() < start:
        time.sleep(0.01)
    cpu0, t0 = _cpu_seconds(bus.pid), time.monotonic()
    results = [s.communicate(timeout=duration + 60)[0].split() for s in senders]
    cpu1, t1 = _cpu_seconds(bus.pid), time.monotonic()
    time.sleep(0.5)  # the frames still queued go out (a full transmit queue is 64 frames: ~8 ms at 1 Mbit/s)
    got = [int(x) for x in receivers.communicate(input="", timeout=120)[0].split()]
    bus.send_signal(2)
    bus.wait(timeout=30)
    s = json.loads(stats.read_text())
    sent = sum(int(r[0]) for r in results)
    return {"bitrate": bitrate, "offered_load": load, "receivers": clients, "offered_fps": round(rate),
            "sent": sent, "send_timeouts": sum(int(r[1]) for r in results), "delivered_min": min(got),
            "lost": sent - min(got), "bus_frames": s.get("frames"), "got": got,
            "dropped_deliveries": s.get("dropped_deliveries"), "bus_load": round(s.get("window_bus_load") or 0.0, 3),
            "timing_error_us": s.get("timing_error_us"), "bus_cpu_percent": round(100 * (cpu1 - cpu0) / (t1 - t0), 1),
            "valid": not late}


def _tree(spec: str) -> tuple[str, str, Path]:
    """(label, its interpreter, its root) of a --trees item."""
    label, _, path = spec.partition("=")
    root = Path(path or label).resolve()
    python = root / ".venv" / "bin" / "python"
    if not python.exists():
        raise SystemExit(f"bench_saturation: error: --trees {spec}: no {python} (run its ./setup-venv.sh)")
    return (label if path else root.name), str(python), root


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bitrates", default="1000000,500000")
    ap.add_argument("--loads", default="0.5,0.8,0.96,1.05", help="offered load, fractions of the wire's capacity")
    ap.add_argument("--clients", default="2,8,16", help="receivers attached")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--trees", default="", help="LABEL=DIR,... : run every point with each tree's .venv (its bus, "
                    "senders and receivers), one after the other, side by side (default: this interpreter)")
    ap.add_argument("--repeat", type=int, default=1, help="run every point this many times (per tree)")
    ap.add_argument("--margin", type=float, default=6.0, help="s the processes of a point have to come up")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    trees = [_tree(t) for t in args.trees.split(",") if t] or [("this", sys.executable, Path.cwd())]
    print(f"# {time.strftime('%Y-%m-%d %H:%M')} {platform.node()} {os.cpu_count()} cores, "
          f"python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="sat") as tmp:
        for bitrate in (int(x) for x in args.bitrates.split(",")):
            for load in (float(x) for x in args.loads.split(",")):
                for clients in (int(x) for x in args.clients.split(",")):
                    for rep in range(args.repeat):
                        for label, python, root in trees:
                            row = {"tree": label, "repeat": rep, **run_point(bitrate, load, clients, args.duration,
                                                                              Path(tmp), python, args.margin, root)}
                            rows.append(row)
                            te = row["timing_error_us"] or {}
                            print(f"{label:>10s} {bitrate // 1000:5d} kbit/s load {load:4.2f} x{clients:2d}: "
                                  f"sent {row['sent']:6d} (timeouts {row['send_timeouts']}), "
                                  f"delivered {row['delivered_min']:6d}, lost {row['lost']:5d}, bus load "
                                  f"{row['bus_load']:.1%}, timing error p50/p99/max {te.get('p50', 0):.1f}/"
                                  f"{te.get('p99', 0):.1f}/{te.get('max', 0):.0f} us, bus CPU {row['bus_cpu_percent']}%"
                                  + ("" if row["valid"] else " (not valid)"), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
