"""`hil report`: metrics and plots from a log alone, without a bus.

- per-joint command counts and rates (RPDO frames on the arm bus), SYNC count;
- bus load per bus: the frames' exact lengths (hil.core.timing) at the bitrate in the log's metadata,
  over the time the log spans;
- RMSD: for the force task, of the measured force (the sensor's force frames, decoded with the DBC)
  against the target, over the task; for free motion, of the master's estimate of the task error
  (the log holds no ground truth);
- plots: force or task error against time, and each joint's share of the commands over time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from cantools.database.errors import DecodeError  # noqa: E402

from hil.core.protocol import SensorCodec  # noqa: E402
from hil.core.timing import frame_bits  # noqa: E402
from hil.logs.mcaplog import LogContents, read_log, run_values  # noqa: E402
from hil.results import figures  # noqa: E402

REPORT_FILES = ("report.json", "task.png", "joint_rates.png")
DEFAULT_BITRATE = 500_000  # a log without a (valid) bitrate_<bus>: a python-can logger's, say
MAX_GRID_POINTS = 5000  # of the joint-rate plot


def json_safe(value):
    """`value` with every NaN or infinity replaced by None: report.json is strict JSON (null)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def report(log: Path, out: Path) -> tuple[dict, LogContents]:
    contents = read_log(log)
    meta, warned = run_values(contents, log)
    contents.warnings += warned
    joint_ids = meta.get("joint_ids", [1, 2, 3, 4, 5, 6, 7])
    zero = meta["task_time_zero_ns"] * 1e-9 if "task_time_zero_ns" in meta else None
    duration = meta.get("duration")
    by_bus: dict[str, list] = {}
    for bus, msg in contents.frames:
        by_bus.setdefault(bus, []).append(msg)
    arm = by_bus.get("arm", [])
    t_first = min((m.timestamp for msgs in by_bus.values() for m in msgs), default=0.0)
    t_last = max((m.timestamp for msgs in by_bus.values() for m in msgs), default=0.0)
    span = max(t_last - t_first, 1e-9)
    # the task starts at the master's first slot: t = 0, or later if the arm was enabled only then
    t0 = min((s["t"] for s in contents.states if s["t"] >= 0.0), default=0.0)
    window = (zero + t0, zero + t0 + duration) if zero is not None and duration else (t_first, t_last)
    in_task = [m for m in arm if window[0] <= m.timestamp < window[1]]
    task_span = max(window[1] - window[0], 1e-9)
    counts = [sum(1 for m in in_task if m.arbitration_id == 0x200 + j) for j in joint_ids]
    loads = {}
    for bus, msgs in by_bus.items():
        bitrate = meta.get(f"bitrate_{bus}", DEFAULT_BITRATE)
        loads[bus] = sum(frame_bits(m) for m in msgs if not m.is_error_frame) / bitrate / span
    metrics = {"log": str(log), "complete": contents.complete, "warning": contents.warning,
               "task": meta.get("task"), "scheme": meta.get("scheme"), "rate": meta.get("rate"),
               "runtime": meta.get("runtime"), "frames": {bus: len(msgs) for bus, msgs in by_bus.items()},
               "span_s": span, "bus_load": loads, "commands_per_joint": counts,
               "command_rate_per_joint": [c / task_span for c in counts],
               "sync_frames": sum(1 for m in in_task if m.arbitration_id == 0x080),
               "events": [f"{t:.6f} {text}" for t, text in contents.events],
               "injected_faults": {bus: meta[f"faults_{bus}"] for bus in ("arm", "sensor") if meta.get(f"faults_{bus}")}}
    t_force, force = _forces(by_bus.get("sensor", []), zero)
    target = meta.get("force_target", 0.0)
    if meta.get("task") == "force" and len(force):
        mask = (t_force >= t0) & (t_force < t0 + (duration or np.inf))
        metrics.update(rmsd=float(np.sqrt(np.mean((target - force[mask]) ** 2))) if mask.any() else None,
                       unit="N", rmsd_source="measured force (sensor frames)")
    elif contents.states:
        err = np.array([s["task_error"] for s in contents.states])
        metrics.update(rmsd=float(np.sqrt(np.mean(err ** 2))), unit="m", rmsd_source="master's estimate")
    metrics = json_safe(metrics)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    plots = ((_plot_signal, (contents, t_force, force, target, meta, out / "task.png")),
             (_plot_joint_rates, (in_task, joint_ids, zero or t_first, out / "joint_rates.png")))
    for plot, args in plots:
        try:
            plot(*args)
        except (ValueError, OverflowError) as exc:  # matplotlib's, on values no axis can span (a damaged log)
            plt.close("all")
            contents.warnings.append(f"{args[-1].name} not drawn: the log's values are beyond what a plot can "
                                     f"show ({exc})")
    return metrics, contents


def _forces(frames, zero):
    codec = SensorCodec()
    t, f = [], []
    for msg in frames:
        try:
            value = codec.decode_force(msg)
        except (ValueError, DecodeError):  # a malformed force frame: not a force
            continue
        if value is not None:
            t.append(msg.timestamp - (zero or 0.0))
            f.append(value[2])
    return np.array(t), np.array(f)


def _plot_signal(contents, t_force, force, target, meta, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if meta.get("task") == "force" and len(force):
        ax.plot(t_force, force, lw=0.8, label="measured force")
        ax.axhline(target, color="grey", ls="--", lw=1, label="target")
        ax.set_ylabel("force [N]")
    else:
        ax.plot([s["t"] for s in contents.states], [s["task_error"] for s in contents.states], lw=0.8,
                label="task error (master's estimate)")
        ax.set_ylabel("task error")
    ax.set_xlabel("task time [s]")
    ax.set_title(f"{_label(meta.get('task'))} task, scheme {_label(meta.get('scheme'))} at {_label(meta.get('rate'))} msg/s")
    ax.legend(loc="upper right")
    figures.save(fig, path, dpi=110)


def _label(value) -> str:
    """A metadata value as plot text: printable ASCII, at most 20 characters ("?" if none)."""
    text = "".join(ch for ch in str(value if value is not None else "?") if " " <= ch <= "~")
    return (text[:19] + "~" if len(text) > 20 else text) or "?"


def _plot_joint_rates(frames, joint_ids, zero, path: Path, window: float = 0.1) -> None:
    """Each joint's share of the command frames over time, as the paper's Fig. 7."""
    index = {0x200 + jid: i for i, jid in enumerate(joint_ids)}
    commands = [(m.timestamp - zero, index[m.arbitration_id]) for m in frames if m.arbitration_id in index]
    t = np.array([c[0] for c in commands])
    # a point every quarter window, at most MAX_GRID_POINTS of them (a long log, or a clock jump)
    step = max(window / 4, (t.max() - t.min()) / MAX_GRID_POINTS) if len(t) else 1.0
    grid = np.arange(t.min() + window / 2, t.max() - window / 2, step) if len(t) else np.zeros(0)
    shares = figures.relative_rates(commands, len(joint_ids), grid, window)
    figures.joint_rates(grid, shares, 0.0, path,
                        title=f"Relative command rate per joint ({window * 1000:.0f} ms window)")
