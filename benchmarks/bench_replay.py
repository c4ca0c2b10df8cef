"""`hil replay` of a simulated force log onto emulated buses: how close to the log's timing it puts the frames.

    .venv/bin/python benchmarks/bench_replay.py                      # this tree, 3 runs (~1 min)
    .venv/bin/python benchmarks/bench_replay.py --trees base=../base-584ad70,now=. --repeat 3

The log: `hil sim --task force --scheme E --rate 450` of the paper-sim scenario (both buses, arm and
sensor, at 1 Mbit/s; 5 s, about 10 000 frames), made once by this tree and replayed by every
tree (each with its own .venv, from its ./setup-venv.sh). Per run: two `hil bus` processes (arm and
sensor at 1 Mbit/s, private socket directory), one recorder process (a python-can Bus on each, as
any listener would be), then `hil replay LOG`, run as a user would run it (an ordinary process).

Reported per run (all p50/p99/max of absolute values, us):
- send lateness: how long after its scheduled send time the replay handed each frame to the bus
  (its own figure, printed by `hil replay`: when the frame's `send` returned, against its time).
  With the timed path (frames handed ahead with their start time) this is how early or late the
  hand-over was against the frame's start time: negative is early, which is the aim, and the
  absolute value is what is printed;
- end-of-frame error (the aim): for every frame, its end-of-frame time on the emulated bus (the
  timestamp the bus delivers it with: its model end time) relative to the replay's start (the
  moment the log's first frame start is scheduled for, `hil replay`'s own clock), minus the logged
  frame's end-of-frame time relative to the log's start (its first frame's start). `hil replay`
  computes it from the echoes of its own frames and prints it; the bus's stamps are UNIX time
  (bus process's offset to CLOCK_MONOTONIC at its start), the replay's schedule is CLOCK_MONOTONIC
  converted with its own offset: `clock_drift_us`, how much UNIX time minus CLOCK_MONOTONIC moved
  between the bus's start and the replay's end, bounds what that conversion can add;
- spacing error (independent of the replay's own figures, from the recorder): frame i's end time
  on the bus minus the first recorded frame's, against the same difference in the log, over both
  buses on one clock (no start offset in it: the first frame's own error is taken out);
- frames: sent by the replay, recorded (per bus), in the log's order and with its data (yes/no);
  with the timed path, how far ahead of its start the replay handed the latest frame over, how many
  it handed over after their start time, and how many the buses read after it (`timed_late`);
- CPU of the replay process (user+system over its whole life, % of one core over its wall time)
  and of each bus process during the replay; the buses' own timing error (delivery against their
  model, from their statistics).

The machine is shared (2 cores): run it under `nice -n 10`, as the other benchmarks, and read
figures side by side from one run. Reports figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BUSES = ("arm", "sensor")
BITRATE = 1_000_000

RECORDER = r"""
import json, select, sys, can
channels, out = sys.argv[1].split(","), sys.argv[2]
buses = {name: can.Bus(interface="hil", channel=name) for name in channels}
print("ready", flush=True)
got = {name: [] for name in channels}
by_fd = {bus.fileno(): name for name, bus in buses.items()}
stdin = sys.stdin.fileno()
while True:
    ready, _, _ = select.select([stdin, *by_fd], [], [], 1.0)
    if stdin in ready:  # told to stop (stdin closed): what has reached it is read, then written
        break
    for fd in ready:
        name = by_fd[fd]
        while (msg := buses[name].recv(0)) is not None:
            got[name].append((msg.timestamp, msg.arbitration_id, bytes(msg.data).hex()))
for name, bus in buses.items():
    while (msg := bus.recv(0.2)) is not None:
        got[name].append((msg.timestamp, msg.arbitration_id, bytes(msg.data).hex()))
    bus.shutdown()
with open(out, "w") as f:
    json.dump(got, f)
"""

# the log's frames as hil replay plans them: (bus, end time relative to the log's start, id, data hex)
LOG_FRAMES = r"""
import json, sys
from pathlib import Path
from hil.core.timing import frame_bits
from hil.live.replay import DEFAULT_BITRATE, plan
p = plan(Path(sys.argv[1]))
print(json.dumps([(bus, offset + frame_bits(msg) / p.bitrates.get(bus, DEFAULT_BITRATE), msg.arbitration_id,
                   bytes(msg.data).hex()) for bus, msg, offset in p.frames]))
"""

N = r"([\d.]+)"
LINE = re.compile(rf"replayed (\d+) frames.*send lateness p50 {N} us, p99 {N} us, max {N} us"
                  rf"(?:; end-of-frame error vs log p50 {N} us, p99 {N} us, max {N} us)?")


TIMED = re.compile(r"handed over at least -?[\d.]+ ms ahead, \d+ late")


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _offset() -> float:
    return time.time() - time.monotonic()


def _pct(values: list[float]) -> dict:
    import numpy as np

    if not values:
        return {"p50": None, "p99": None, "max": None}
    us = np.abs(np.array(values)) * 1e6
    return {"p50": round(float(np.percentile(us, 50)), 1), "p99": round(float(np.percentile(us, 99)), 1),
            "max": round(float(us.max()), 1)}


def make_log(python: str, root: Path, out: Path) -> Path:
    subprocess.run([python, "-m", "hil.cli", "sim", "--scenario", "paper-sim", "--task", "force", "--scheme", "E",
                    "--rate", "450", "--out", str(out)], cwd=root, check=True, stdout=subprocess.DEVNULL)
    return out / "log.mcap"


def run_once(python: str, root: Path, log: Path, log_frames: list, workdir: Path, timeout: float = 120) -> dict:
    sock_dir = workdir / "sock"
    sock_dir.mkdir(exist_ok=True)
    env = {**os.environ, "CANARM_HIL_DIR": str(sock_dir)}
    offset_at_start = _offset()
    buses = {}
    for name in BUSES:
        stats = workdir / f"{name}.json"
        stats.unlink(missing_ok=True)
        buses[name] = subprocess.Popen([python, "-m", "hil.cli", "bus", "--channel", name, "--bitrate", str(BITRATE),
                                        "--stats", str(stats)], env=env, cwd=root,
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 30
    for name, bus in buses.items():
        while not (sock_dir / f"{name}.sock").exists():
            if time.monotonic() > deadline or bus.poll() is not None:
                raise RuntimeError(f"bus {name} did not start: {bus.stdout.read() if bus.stdout else ''}")
            time.sleep(0.05)
    recorded = workdir / "recorded.json"
    recorded.unlink(missing_ok=True)
    recorder = subprocess.Popen([python, "-c", RECORDER, ",".join(BUSES), str(recorded)], env=env, cwd=root,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert recorder.stdout is not None and recorder.stdout.readline().strip() == "ready"
    bus_cpu0 = {name: _cpu_seconds(bus.pid) for name, bus in buses.items()}
    t0 = time.monotonic()
    replay = subprocess.Popen([python, "-m", "hil.cli", "replay", str(log)], env=env, cwd=root,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(replay.pid, 0)
    wall = time.monotonic() - t0
    replay.returncode = os.waitstatus_to_exitcode(status)
    out, err = replay.stdout.read(), replay.stderr.read()
    bus_cpu = {name: _cpu_seconds(bus.pid) - bus_cpu0[name] for name, bus in buses.items()}
    offset_at_end = _offset()
    recorder.communicate(input="", timeout=timeout)
    for bus in buses.values():
        bus.send_signal(2)
    for bus in buses.values():
        bus.wait(timeout=30)
    if replay.returncode != 0:
        raise RuntimeError(f"hil replay failed ({replay.returncode}): {out}{err}")
    m = LINE.search(out)
    if m is None:
        raise RuntimeError(f"hil replay printed no figures: {out!r}")
    fig = [float(x) if x is not None else None for x in m.groups()]
    got = json.loads(recorded.read_text())
    # the log's frames per bus, in order, against what the recorder saw on each bus
    in_order = True
    merged = []
    for name in BUSES:
        want = [(ident, data) for bus, _, ident, data in log_frames if bus == name]
        seen = [(ident, data) for _, ident, data in got.get(name, [])]
        in_order &= want == seen
        ends = [end for bus, end, _, _ in log_frames if bus == name]
        merged += [(stamp, end) for (stamp, _, _), end in zip(got.get(name, []), ends)]
    merged.sort(key=lambda x: x[1])
    spacing = [(stamp - merged[0][0]) - (end - merged[0][1]) for stamp, end in merged] if merged else []
    bus_stats = {name: json.loads((workdir / f"{name}.json").read_text()) for name in BUSES}
    return {"frames_sent": int(fig[0]), "frames_in_log": len(log_frames),
            "recorded": {name: len(got.get(name, [])) for name in BUSES}, "log_order_and_data": in_order,
            "send_lateness_us": {"p50": fig[1], "p99": fig[2], "max": fig[3]},
            "end_of_frame_error_us": {"p50": fig[4], "p99": fig[5], "max": fig[6]},
            "spacing_error_us": _pct(spacing),
            "replay_cpu_percent": round(100 * (usage.ru_utime + usage.ru_stime) / wall, 1),
            "replay_cpu_s": round(usage.ru_utime + usage.ru_stime, 2), "replay_wall_s": round(wall, 2),
            "bus_cpu_percent": {name: round(100 * bus_cpu[name] / wall, 1) for name in BUSES},
            "bus_timing_error_us": {name: bus_stats[name].get("timing_error_us") for name in BUSES},
            "timed_late": {name: bus_stats[name].get("timed_late") for name in BUSES},
            "clock_drift_us": round((offset_at_end - offset_at_start) * 1e6, 1),
            "handed_over": (TIMED.search(out).group(0) if TIMED.search(out) else "when due (no timed frames)"),
            "replay_output": out.strip().splitlines()[-1]}


def _tree(spec: str) -> tuple[str, str, Path]:
    label, _, path = spec.partition("=")
    root = Path(path or label).resolve()
    python = root / ".venv" / "bin" / "python"
    if not python.exists():
        raise SystemExit(f"bench_replay: error: --trees {spec}: no {python} (run its ./setup-venv.sh)")
    return (label if path else root.name), str(python), root


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trees", default="", help="LABEL=DIR,... : run with each tree's .venv (its buses, recorder "
                    "and replay), one after the other, side by side (default: this interpreter and tree)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per tree (interleaved)")
    ap.add_argument("--log", type=Path, default=None, help="replay this log instead of making one")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    trees = [_tree(t) for t in args.trees.split(",") if t] or [("this", sys.executable, Path.cwd())]
    print(f"# {time.strftime('%Y-%m-%d %H:%M %Z')} {platform.node()} {os.cpu_count()} cores, "
          f"python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}, niceness {os.nice(0)}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="replay") as tmp:
        work = Path(tmp)
        here = Path(__file__).resolve().parents[1]  # the log, and its frames as planned, by this tree
        log = args.log or make_log(sys.executable, here, work / "sim")
        frames = json.loads(subprocess.run([sys.executable, "-c", LOG_FRAMES, str(log)], cwd=here, check=True,
                                           capture_output=True, text=True).stdout)
        print(f"# log {log if args.log else 'hil sim --task force --scheme E --rate 450 (paper-sim)'}: "
              f"{len(frames)} frames, {frames[-1][1]:.2f} s")
        for rep in range(args.repeat):
            for label, python, root in trees:
                row = {"tree": label, "repeat": rep, **run_once(python, root, log, frames, work)}
                rows.append(row)
                la, eof, sp = row["send_lateness_us"], row["end_of_frame_error_us"], row["spacing_error_us"]
                print(f"{label:>8s} #{rep}: sent {row['frames_sent']}/{row['frames_in_log']}, recorded "
                      f"{sum(row['recorded'].values())} ({'log order and data' if row['log_order_and_data'] else 'NOT in log order/data'}); "
                      f"send lateness p50/p99/max {la['p50']}/{la['p99']}/{la['max']} us; end-of-frame error "
                      f"{eof['p50']}/{eof['p99']}/{eof['max']} us; spacing error {sp['p50']}/{sp['p99']}/{sp['max']} us; "
                      f"replay CPU {row['replay_cpu_percent']}% ({row['replay_cpu_s']} s in {row['replay_wall_s']} s); "
                      f"bus CPU {'/'.join(str(v) for v in row['bus_cpu_percent'].values())}%; bus timing error p99 "
                      f"{'/'.join(str(round((v or {}).get('p99') or 0, 1)) for v in row['bus_timing_error_us'].values())} us; "
                      f"clock drift {row['clock_drift_us']} us; {row['handed_over']}, timed_late on the buses "
                      f"{'/'.join(str(v) for v in row['timed_late'].values())}", flush=True)
    print("# medians over the runs")
    for label, _, _ in trees:
        mine = [r for r in rows if r["tree"] == label]

        def med(key, sub, mine=mine):
            values = [r[key][sub] for r in mine if r[key][sub] is not None]
            return statistics.median(values) if values else None

        print(f"{label:>8s}: end-of-frame error p50 {med('end_of_frame_error_us', 'p50')} p99 "
              f"{med('end_of_frame_error_us', 'p99')} max {med('end_of_frame_error_us', 'max')} us; send lateness p50 "
              f"{med('send_lateness_us', 'p50')} p99 {med('send_lateness_us', 'p99')} us; spacing error p99 "
              f"{med('spacing_error_us', 'p99')} us; replay CPU {statistics.median(r['replay_cpu_percent'] for r in mine)}%")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
