"""`hil up`: run a whole emulated arm as separate processes and supervise them.

Order: the two bus processes, the 7 joints and the sensor (they share the plant state through shared
memory), then the master. Each sets itself up and says it is ready (hil.live.startgate); once all
are, task time 0 is fixed `startup` s ahead (for the master's boot-up and enable sequence) and sent to
all, so the task starts on time however long the slowest process took to import and build its models.
Children run in their own session: Ctrl-C reaches only the supervisor, which first interrupts the
master (it commands the arm to zero and writes its outputs), then stops the joints, the sensor and
the buses. A child that dies stops the run: the rest are stopped and `hil up` exits non-zero naming
the child and its last error line, and writes metrics.json with the fault (a bus process that died:
"bus arm lost: ..."). Children die with their supervisor whatever kills it: each asks the kernel
for SIGTERM when `hil up` ends (PR_SET_PDEATHSIG), and checks before it runs that `hil up` has not
already gone. Two `hil up` on one socket directory cannot run at once: each claims its buses with a
lock file (flock, held by every process of the run), and the second exits 2 at once, touching none
of the first's files. While it runs, a recorder copies the joints' motion segments from
shared memory (hil.live.truth); the true state at the sample times is evaluated after the run, as
the simulator does.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.config.assemble import arm_codec, arm_model, check_rate, make_task, sensor_codec, surface
from hil.config.scenario import Scenario
from hil.live.realtime import master_cpu_split, pin
from hil.live.shmplant import SharedPlant
from hil.live.startgate import StartGate, wait_all_ready
from hil.live.truth import TruthAccumulator, TruthRecorder
from hil.live.wire import bus_running, socket_path
from hil.results.metrics import is_stable
from master.schedulers import make_scheduler

HIL = [sys.executable, "-m", "hil.cli"]


@dataclass
class Child:
    name: str
    args: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0
    returncode: int | None = None
    cpu_s: float = 0.0
    wall_s: float = 0.0
    expected_exit: bool = False

    def last_error(self) -> str:
        """The child's last `hil: error:` line (the CLI's report of a user error), else its last line:
        a library may print after the error (python-can warns of a bus that failed half-opened)."""
        try:
            lines = [ln for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        errors = [ln for ln in lines if ln.startswith("hil: error:")]
        return errors[-1] if errors else (lines[-1] if lines else "")

    def exit_message(self) -> str:
        code = self.returncode
        last = self.last_error()
        if code is not None and code < 0:  # killed: its last line is no error, unless it is one
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            said = f": {last}" if last.startswith("hil: error:") or "Error" in last else ""
            return f"{self.name} exited with code {code} (killed by {name}){said}"
        return f"{self.name} exited with code {code}: {last or 'no output'}"

    def fault(self) -> str:
        """This child's death as a run's fault: a bus process's names its bus ("bus arm lost: ...")."""
        if self.name.startswith("bus-"):
            return f"bus {self.name[4:]} lost: {self.exit_message()}"
        return self.exit_message()


PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent ends (Linux)


def _prctl():
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


def die_with_parent(parent: int, sig: int = signal.SIGTERM):
    """A `preexec_fn` for Popen: the child gets `sig` when `parent` (this process) ends, whatever
    ends it (SIGKILL included), and ends at once if `parent` has already gone by the time it asks
    (the race between fork and prctl). SIGTERM, so that the master still writes what it recorded
    and a bus removes its socket. Elsewhere than Linux: nothing.

    A preexec_fn is safe only while the spawning process has one thread: the supervisor spawns all
    its children before it starts its truth recorder thread."""
    prctl = _prctl()  # looked up here, before the fork

    def in_child() -> None:
        if prctl is None:
            return
        prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:
            os.kill(os.getpid(), sig)

    return in_child


class BusClaimed(RuntimeError):
    """Another `hil up` holds the buses (exit code 2)."""


def claim_buses(channels) -> list[int]:
    """Lock one file per bus next to its socket (flock, taken at once or not at all): descriptors
    that every process of the run inherits, so that the claim lasts until the last of them ends,
    and a second `hil up` started at the same moment finds it taken. Raises BusClaimed."""
    fds: list[int] = []
    try:
        for channel in channels:
            path = socket_path(channel).with_suffix(".lock")
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
            fds.append(fd)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.pread(fd, 32, 0).decode(errors="replace").strip()
                raise BusClaimed(f"the emulated bus {channel!r} is in use by another hil up"
                                 + (f" (pid {owner})" if owner else "") + f": {path} is locked") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except BaseException:
        for fd in fds:
            os.close(fd)
        raise
    return fds


@dataclass
class UpResult:
    exit_code: int
    metrics: dict = field(default_factory=dict)
    message: str = ""


def process_cpu_s(pid: int | None = None) -> float | None:
    """CPU seconds (user + system) a process has used so far: another one from /proc (Linux), this
    one (all its threads) from getrusage; None where that is not available."""
    if pid is None:
        import resource

        usage = resource.getrusage(resource.RUSAGE_SELF)
        return usage.ru_utime + usage.ru_stime
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    except (OSError, ValueError, IndexError):
        return None


def child_processes(pid: int) -> list[tuple[int, str]]:
    """(pid, name) of a process's children (Linux /proc; [] elsewhere)."""
    try:
        pids = [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []
    out = []
    for child in pids:
        try:
            out.append((child, Path(f"/proc/{child}/comm").read_text().strip()))
        except OSError:
            pass
    return out


def process_alive(pid: int) -> bool:
    """True while a process exists and is not a zombie (Linux /proc)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class Supervisor:
    def __init__(self, echo=print, keep_fds: tuple[int, ...] = ()) -> None:
        self.children: list[Child] = []
        self.keep_fds = tuple(keep_fds)  # inherited by every child (the bus claim)
        self.helpers: dict[int, str] = {}  # pid -> name of the children's own children (the master's log writer)
        self.echo = echo

    def find_helpers(self) -> dict[int, str]:
        for c in self.children:
            if c.returncode is None:
                for pid, comm in child_processes(c.proc.pid):
                    self.helpers.setdefault(pid, f"{c.name}-{comm}")
        return self.helpers

    def cpu_snapshot(self) -> tuple[float, dict[str, float | None]]:
        """(monotonic time, CPU seconds so far of every running child, of the children's own children
        (as "master-mcap-log") and of "supervisor")."""
        cpu = {c.name: process_cpu_s(c.proc.pid) for c in self.children if c.returncode is None}
        for pid, name in self.find_helpers().items():
            cpu[name] = process_cpu_s(pid)
        cpu["supervisor"] = process_cpu_s()
        return time.monotonic(), cpu

    def wait_helpers(self, timeout: float = 10.0) -> None:
        """Wait for the children's children to end: a master that was killed leaves its log writer
        finishing the file."""
        end = time.monotonic() + timeout
        while any(process_alive(pid) for pid in self.helpers) and time.monotonic() < end:
            time.sleep(0.01)

    def spawn(self, name: str, args: list[str], logdir: Path, gate: StartGate | None = None) -> Child:
        """Start `hil ARGS` as child `name`, its output in logdir/NAME.log; with a gate, the child
        gets its task start through it (``--start-fd``)."""
        fds: tuple[int, ...] = ()
        if gate is not None:
            fds = (gate.child_fd(name),)
            args = [*args, "--start-fd", str(fds[0])]
        child = Child(name, args, logdir / f"{name}.log")
        log = open(child.log, "wb")
        try:
            child.proc = subprocess.Popen(HIL + args, stdout=log, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, start_new_session=True,
                                          pass_fds=fds + self.keep_fds, preexec_fn=die_with_parent(os.getpid()))
        finally:
            log.close()
            if gate is not None:
                gate.spawned(name)
        child.started = time.monotonic()
        self.children.append(child)
        self.echo(f"  started {name} (pid {child.proc.pid})")
        return child

    def reap(self, block: bool = False) -> Child | None:
        """Collect one exited child (with its CPU time); None if none exited."""
        for child in self.children:
            if child.returncode is None:
                try:
                    pid, status, usage = os.wait4(child.proc.pid, 0 if block else os.WNOHANG)
                except ChildProcessError:
                    pid, status, usage = child.proc.pid, 0, None
                if pid:
                    child.returncode = os.waitstatus_to_exitcode(status)
                    child.proc.returncode = child.returncode
                    child.wall_s = time.monotonic() - child.started
                    if usage is not None:
                        child.cpu_s = usage.ru_utime + usage.ru_stime
                    return child
        return None

    def collect(self) -> list[Child]:
        """Reap every child that has exited; those that exited unasked."""
        gone = []
        while (child := self.reap()) is not None:
            if not child.expected_exit:
                gone.append(child)
        return gone

    def signal(self, child: Child, sig: int) -> None:
        if child.returncode is None:
            child.expected_exit = True
            try:
                child.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait_for(self, child: Child, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while child.returncode is None and time.monotonic() < end:
            if self.reap() is None:
                time.sleep(0.01)
        return child.returncode is not None

    def stop(self, children: list[Child], timeout: float = 3.0) -> None:
        for child in children:
            self.signal(child, signal.SIGTERM)
        for child in children:
            if not self.wait_for(child, timeout):
                child.proc.kill()
                self.wait_for(child, 1.0)


def up(s: Scenario, scenario_arg: str, task: str, scheme: str, rate: float, duration: float | None, out: Path,
       startup: float = 1.0, echo=print, bridge: str | None = None, priority: str = "realtime",
       pin_master: bool = True, ready_timeout: float = 120.0, poll_idle: bool = False,
       overrides: tuple[str, ...] = ()) -> UpResult:
    """Run the arm; return the exit code and the metrics (also written to out/metrics.json).

    `s` is the scenario as run; `overrides` (`--set SECTION.KEY=VALUE` texts) are handed to every
    child that loads it, so that they all run the same. `startup`: seconds from the moment every process is ready (hil.live.startgate) to task time 0,
    for the master's boot-up and enable sequence; `ready_timeout`: how long processes may take to be
    ready; `priority` and `poll_idle`: the emulated hardware's scheduling (hil.live.realtime).

    Exit code 2 (nothing started, nothing written): the buses are taken (another `hil up`, or a
    `hil bus` on them). 1: a runtime fault, named in metrics.json's `fault` (written whenever the
    processes were started)."""
    codec = arm_codec(s)
    check_rate(s, codec, rate)
    task_obj = make_task(s, task)
    duration = s.task.duration if duration is None else duration
    sync = make_scheduler(scheme, len(s.joints.node_ids)).synchronized
    try:  # before anything is written: a second hil up must not touch the first one's files
        claim = claim_buses(("arm", "sensor"))
    except BusClaimed as exc:
        return UpResult(2, message=str(exc))
    try:
        for channel in ("arm", "sensor"):
            if bus_running(channel):
                return UpResult(2, message=f"an emulated bus {channel!r} is already running on "
                                           f"{socket_path(channel)} (another hil up, or a hil bus?)")
        return _up(s, scenario_arg, task, task_obj, scheme, rate, duration, out, startup, echo, bridge, priority,
                   pin_master, ready_timeout, poll_idle, overrides, sync, claim)
    finally:
        for fd in claim:
            os.close(fd)


def _up(s, scenario_arg, task, task_obj, scheme, rate, duration, out, startup, echo, bridge, priority,
        pin_master, ready_timeout, poll_idle, overrides, sync, claim) -> UpResult:
    out.mkdir(parents=True, exist_ok=True)
    logdir = out / "logs"
    logdir.mkdir(exist_ok=True)
    plant_name = f"canarm-hil-{os.getpid()}"
    plant = SharedPlant(plant_name, len(s.joints.node_ids), create=True)
    sup = Supervisor(echo, keep_fds=claim)
    # CPU placement waits until just before the task: start-up (imports, bring-up) uses every core
    placement = master_cpu_split() if pin_master else None
    previous_cpus = os.sched_getaffinity(0) if placement else None
    recorder: TruthRecorder | None = None
    truth_end = 0.0
    interrupted = False
    failure: Child | None = None
    gone: list[Child] = []  # children that exited unasked, in the order seen
    master = None
    previous_handler = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        nonlocal interrupted
        interrupted = True

    def early(code: int, message: str, process: Child | None = None) -> UpResult:
        """A run that ended before its task: metrics.json names why (unless the user must fix it, 2)."""
        if code != 2:
            _write_json(out / "metrics.json", {"task": task, "scheme": scheme.upper(), "rate": rate,
                                               "duration": duration, "scenario": s.name, "runtime": "live",
                                               "stable": False, "fault": message,
                                               "fault_process": process.name if process else None})
        return UpResult(code, message=message)

    signal.signal(signal.SIGINT, on_sigint)
    signal.signal(signal.SIGTERM, on_sigint)
    gate = StartGate()
    try:
        echo(f"hil up: {task} task, scheme {scheme}, {rate:g} msg/s for {duration:g} s (scenario {s.name})")
        hardware = ["--priority", priority, *(["--poll-idle"] if poll_idle else [])]
        t_launch = time.monotonic()
        buses = [sup.spawn("bus-arm", ["bus", "--channel", "arm", "--bitrate", str(s.arm_bus.bitrate),
                                       "--stats", str(out / "bus-arm.json"), *hardware, *_fault_args(s, s.arm_bus),
                                       *(["--bridge", bridge] if bridge else [])], logdir, gate),
                 sup.spawn("bus-sensor", ["bus", "--channel", "sensor", "--bitrate", str(s.sensor_bus.bitrate),
                                          "--stats", str(out / "bus-sensor.json"), *hardware,
                                          *_fault_args(s, s.sensor_bus)],
                           logdir, gate)]
        end = time.monotonic() + ready_timeout
        while not all(socket_path(c).exists() for c in ("arm", "sensor")):
            failed = [b for b in buses if b.proc.poll() is not None]
            if failed:
                for b in failed:
                    b.returncode = b.proc.returncode
                user_error = any(b.returncode == 2 for b in failed)  # e.g. a --bridge that cannot be opened
                return early(2 if user_error else 1, "the bus processes did not start: " + "; ".join(
                    b.exit_message() for b in failed), failed[0])
            if time.monotonic() > end:
                return early(1, f"the bus processes did not open their sockets within {ready_timeout:g} s: "
                                + "; ".join(f"{b.name}: {b.last_error() or 'no output'}" for b in buses))
            time.sleep(0.01)
        common = ["--scenario", scenario_arg, *[arg for item in overrides for arg in ("--set", item)]]
        nodes = spawn_devices(sup, s, plant_name, common, hardware, sync, logdir, gate)
        master = sup.spawn("master", ["master", *common, "--task", task, "--scheme", scheme, "--rate", repr(rate),
                                      "--duration", repr(duration), "--out", str(out), "--channel", "arm",
                                      "--sensor-channel", "sensor", *_fault_overrides(s)], logdir, gate)

        # every process sets itself up (imports, models, buses), then task time 0 is fixed `startup` s ahead
        def keep_going() -> bool:
            nonlocal failure
            child = sup.reap()
            if child is not None and not child.expected_exit:
                failure = child
            return failure is None and not interrupted

        not_ready = wait_all_ready(gate, ready_timeout, keep_going)
        if failure is not None or interrupted or not_ready:
            sup.stop(sup.children)
            if failure is not None:
                return early(1, failure.fault(), failure)
            if interrupted:
                return early(130, "interrupted before the task started")
            return early(1, f"not ready within {ready_timeout:g} s: {', '.join(not_ready)}")
        epoch = time.monotonic() + startup
        gate.release(epoch, duration)
        echo(f"  every process is ready ({time.monotonic() - t_launch:.1f} s after launch); "
             f"the task starts in {startup:g} s")
        end = time.monotonic() + 10
        while not plant.published() and time.monotonic() < end:
            time.sleep(0.01)
        # the truth is evaluated as the run goes: its RMSD's sums are kept, not every segment
        accumulator = TruthAccumulator(arm_model(s), task_obj, surface(s), s.stability.settle)
        recorder = TruthRecorder(plant, sample_period=s.sample_period, on_samples=accumulator.add,
                                 clock=lambda: time.monotonic() - epoch)
        recorder.start()
        last_report = time.monotonic()
        # CPU snapshots at task time 0 and just before the task's end (the master's helpers end with it)
        cpu_marks = []
        cpu_end = duration - min(0.1, duration / 10)
        while master.returncode is None:
            t = time.monotonic() - epoch
            if placement is not None and t >= -0.25:
                _place(sup, master, placement, echo)
                placement = None
            if len(cpu_marks) < 2 and t >= (0.0 if not cpu_marks else cpu_end):
                cpu_marks.append(sup.cpu_snapshot())
            if interrupted:
                echo("hil up: interrupted: stopping the arm")
                sup.signal(master, signal.SIGINT)
                sup.wait_for(master, 5.0)
                break
            child = sup.reap()
            if child is not None and child is not master and not child.expected_exit:
                failure = child
                break
            if child is None:
                time.sleep(0.02)
            if time.monotonic() - last_report > 1.0:
                last_report = time.monotonic()
                t = time.monotonic() - epoch
                if t > 0:
                    echo(f"  t = {min(t, duration):5.1f} s  ({recorder.segments} joint motion segments recorded)")
        if failure is not None:
            gone.append(failure)
            # a bus gone: the master finds it lost and stops the arm itself (its fault names the bus)
            if not (failure.name.startswith("bus-") and sup.wait_for(master, 2.0)):
                sup.signal(master, signal.SIGINT)
                sup.wait_for(master, 5.0)
        recorder.stop()
        truth_end = min(duration, time.monotonic() - epoch)
        recorder.finish(truth_end)
        gone += sup.collect()  # before the rest are stopped: who else died unasked (a bus, then its joints)
        sup.stop(nodes)
        sup.stop(buses)
        sup.wait_helpers()
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if previous_cpus:
            pin(0, previous_cpus)
        if recorder is not None:
            recorder.stop()
        # what still runs after a failure: asked to stop (a bus then removes its socket), killed if it does not
        sup.stop([child for child in sup.children if child.returncode is None], timeout=2.0)
        plant.close()
        gate.close()

    # the cause of a failed run: a bus process that died before the processes on it
    cause = next((c for c in gone if c.name.startswith("bus-")), gone[0] if gone else None)
    # (no samples where a joint never published its state: no truth)
    metrics = _metrics(s, task, scheme, rate, duration, out, accumulator.rmsd(), accumulator.n, sup, cpu_marks)
    metrics["master_fault"] = metrics["fault"]  # the master's own (master.json)
    metrics["fault_process"] = None
    if cause is not None:
        metrics["fault"], metrics["fault_process"] = cause.fault(), cause.name
    elif metrics["fault"] is None and recorder.error is not None:
        metrics["fault"] = recorder.error
    elif metrics["fault"] is None and master.returncode not in (0, None) and not interrupted:
        metrics["fault"] = master.exit_message()
    metrics["stable"] = bool(metrics["stable"] and metrics["fault"] is None)
    _write_json(out / "metrics.json", metrics)
    if cause is not None:
        return UpResult(1, metrics, cause.exit_message())
    if recorder.error is not None:
        return UpResult(1, metrics, recorder.error)
    code = 0 if master.returncode == 0 and not interrupted else (130 if interrupted else 1)
    if master.returncode not in (0, None) and not interrupted:
        return UpResult(code, metrics, master.exit_message())
    late = late_start(metrics, rate)
    if late and not interrupted:
        return UpResult(1, metrics, late)
    return UpResult(code, metrics, "interrupted" if interrupted else "")


def _json_safe(value):
    """NaN and infinities as null (JSON has no such numbers: a strict reader refuses the file)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(_json_safe(data), indent=2, sort_keys=True, allow_nan=False) + "\n")


def _fault_args(s: Scenario, section) -> list[str]:
    """`hil bus` arguments for a bus section's injected faults, drawn from the scenario's seed."""
    if not section.faults:
        return []
    return [arg for spec in section.faults for arg in ("--fault", spec)] + ["--seed", str(s.seed)]


def _fault_overrides(s: Scenario) -> list[str]:
    """`--set` arguments that give the master the buses' fault rules as run (`hil up --fault` adds
    to the file's), so that its log's metadata records them."""
    return [arg for name in ("arm_bus", "sensor_bus") if getattr(s, name).faults
            for arg in ("--set", f"{name}.faults={json.dumps(getattr(s, name).faults)}")]


def late_start(metrics: dict, rate: float) -> str:
    """Why a run did not run the task from t = 0 (the master entered its run phase late), or ""."""
    first = metrics.get("first_slot")
    if metrics.get("fault") is None and (first is None or first > 2.0 / rate):
        if first is None:
            return "the master never reached its run phase in the task's time (give a longer --startup)"
        return (f"the master's first slot came at t = {first:.3f} s, not 0: its task ran that much behind the "
                f"emulated world and the truth (give a longer --startup)")
    return ""


def _place(sup: Supervisor, master: Child, placement: tuple[set[int], set[int]], echo) -> None:
    """The master on its own CPU, every other child and this process on the rest."""
    hardware, own = placement
    moved = pin(master.proc.pid, own)
    for child in sup.children:
        if child is not master and child.returncode is None:
            moved = pin(child.proc.pid, hardware) and moved
    for pid in sup.find_helpers():  # the master's log writer is not part of its control loop
        moved = pin(pid, hardware) and moved
    moved = pin(0, hardware) and moved
    echo(f"  CPUs: master on {sorted(own)}, buses, devices, supervisor and the master's log writer on "
         f"{sorted(hardware)}"
         + ("" if moved else " (not every process could be moved)"))


def _own_cpu_percent(sup) -> float | None:
    """This process's CPU (the supervisor and its truth recorder), over the run."""
    wall = max((c.wall_s for c in sup.children), default=0.0)
    return round(100 * process_cpu_s() / wall, 1) if wall else None


def _task_cpu_percent(marks) -> dict[str, float | None] | None:
    """CPU per process, % of one core, between the snapshots at task time 0 and 0.1 s before its end."""
    if len(marks) < 2:
        return None
    (t0, cpu0), (t1, cpu1) = marks
    # a process first seen at the end mark (a helper forked after the first) used no CPU before it
    cpu0 = {**{name: 0.0 for name in cpu1}, **cpu0}
    return {name: (round(100 * (cpu1[name] - start) / (t1 - t0), 1)
                   if start is not None and cpu1.get(name) is not None else None)
            for name, start in cpu0.items()}


def _metrics(s, task, scheme, rate, duration, out, truth: dict, samples: int, sup, cpu_marks=()) -> dict:
    """`truth`: the RMSDs (hil.results.metrics.rmsd's, or TruthAccumulator's) over `samples` sample times."""
    def load(name):
        path = out / name
        return json.loads(path.read_text()) if path.exists() else {}

    master, arm_bus, sensor_bus = load("master.json"), load("bus-arm.json"), load("bus-sensor.json")
    lifetime = {**{c.name: round(100 * c.cpu_s / c.wall_s, 1) if c.wall_s else None for c in sup.children},
                "supervisor": _own_cpu_percent(sup)}
    metrics = {"task": task, "scheme": scheme.upper(), "rate": rate, "duration": duration, "scenario": s.name,
               "runtime": "live", **truth}
    threshold = getattr(s.stability, task)
    metrics.update({
        "stable": bool(master) and is_stable(metrics, threshold, master.get("fault")),
        "stable_threshold": threshold,
        "achieved_rate": master.get("achieved_rate"),
        "commands_per_joint": master.get("commands_per_joint"),
        "sync_frames": master.get("sync_frames"),
        "deadline_misses": master.get("deadline_misses"),
        "skipped_slots": master.get("skipped_slots"),  # passed during stalls of the master (not sent late)
        "master_timer_lateness_us": master.get("timer_lateness_us"),
        "master_timer_cpu_us": master.get("timer_cpu_us"),  # CPU per slot / heartbeat wake-up
        "master_frame_cpu_us": master.get("frame_cpu_us"),  # CPU per frame received (batched: its logging in the slot)
        "fault": master.get("fault"),
        "first_slot": master.get("first_slot"),  # s of task time: 0 unless the master was late for the task
        "events": master.get("events", []),
        "bus_load": arm_bus.get("window_bus_load"),
        "frames": {"arm": arm_bus.get("window_frames"), "sensor": sensor_bus.get("window_frames")},
        "timing_error_us": arm_bus.get("timing_error_us"),
        "sensor_timing_error_us": sensor_bus.get("timing_error_us"),
        "truth_samples": samples,
        # during the task (start-up imports left out) where /proc allows, else over each whole life
        "cpu_percent": _task_cpu_percent(cpu_marks) or lifetime,
        "cpu_percent_lifetime": lifetime,
    })
    injected = {name: bus["injected_faults"] for name, bus in (("arm", arm_bus), ("sensor", sensor_bus))
                if "injected_faults" in bus}
    if injected:  # (the bus processes' whole life)
        metrics["injected_faults"] = injected
        # what the faults did, where a reader looks first: nodes gone bus-off, heartbeats that never came
        metrics["bus_off"] = {name: faults.get("bus_off", 0) for name, faults in injected.items()}
        heartbeats = {"arm": arm_codec(s).heartbeat_ids(), "sensor": sensor_codec(s).heartbeat_ids()}
        metrics["lost_heartbeats"] = {name: lost_heartbeats(faults, heartbeats[name]) for name, faults in injected.items()}
    return metrics


def spawn_devices(sup, s: Scenario, plant_name: str, common: list[str], hardware: list[str], sync: bool, logdir,
                  gate) -> list:
    """The emulated hardware's processes: one per joint on the arm bus (latching commands until SYNC
    with `sync`), and the F/T sensor on its own bus; they share the plant `plant_name`."""
    nodes = [sup.spawn(f"joint{nid}", ["joint", "--id", str(nid), "--plant", plant_name, *common, *hardware,
                                       *(["--sync"] if sync else []), "--channel", "arm"], logdir, gate)
             for nid in s.joints.node_ids]
    nodes.append(sup.spawn("sensor", ["sensor", "--plant", plant_name, *common, *hardware, "--channel", "sensor"],
                           logdir, gate))
    return nodes


def lost_heartbeats(faults: dict, heartbeat_ids: set[int]) -> int:
    """Heartbeat frames (the identifiers the DBC gives them) that never reached the wire: dropped, or
    lost to their sender being bus-off (a bus's injected_faults statistics)."""
    return sum(n for key in ("dropped_per_id", "lost_bus_off_per_id")
               for ident, n in faults.get(key, {}).items() if int(ident, 16) in heartbeat_ids)


def up_without_master(s: Scenario, scenario_arg: str, duration: float | None, out: Path, echo=print,
                      bridge: str | None = None, priority: str = "realtime", poll_idle: bool = False,
                      ready_timeout: float = 120.0, overrides: tuple[str, ...] = ()) -> UpResult:
    """`hil up --master none`: the buses, the joints and the sensor, and no master, until `duration`
    s have passed (None: until Ctrl-C or SIGTERM), for a master of the user's own (the `canopen`
    package, ros2_canopen through --bridge, a PLC). The joints boot into pre-operational and wait for
    NMT; their watchdog is armed only in operational. Exit 0 at the end, 1 if a child died, 2 if the
    buses are taken (claimed as by `up`)."""
    try:
        claim = claim_buses(("arm", "sensor"))
    except BusClaimed as exc:
        return UpResult(2, message=str(exc))
    try:
        return _up_without_master(s, scenario_arg, duration, out, echo, bridge, priority, poll_idle, ready_timeout,
                                  overrides, claim)
    finally:
        for fd in claim:
            os.close(fd)


def _up_without_master(s, scenario_arg, duration, out, echo, bridge, priority, poll_idle, ready_timeout, overrides,
                       claim) -> UpResult:
    out.mkdir(parents=True, exist_ok=True)
    logdir = out / "logs"
    logdir.mkdir(exist_ok=True)
    for channel in ("arm", "sensor"):
        if bus_running(channel):
            return UpResult(2, message=f"an emulated bus {channel!r} is already running on "
                                       f"{socket_path(channel)} (another hil up?)")
    plant_name = f"canarm-hil-{os.getpid()}"
    plant = SharedPlant(plant_name, len(s.joints.node_ids), create=True)
    sup = Supervisor(echo, keep_fds=claim)
    gate = StartGate()
    stop = False
    failure: Child | None = None
    previous_handler = signal.getsignal(signal.SIGINT)

    def on_signal(signum, frame):
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        hardware = ["--priority", priority, *(["--poll-idle"] if poll_idle else [])]
        buses = [sup.spawn(f"bus-{channel}", ["bus", "--channel", channel, "--bitrate", str(section.bitrate),
                                              "--stats", str(out / f"bus-{channel}.json"), *hardware,
                                              *_fault_args(s, section),
                                              *(["--bridge", bridge] if bridge and channel == "arm" else [])],
                           logdir, gate)
                 for channel, section in (("arm", s.arm_bus), ("sensor", s.sensor_bus))]
        end = time.monotonic() + ready_timeout
        while not all(socket_path(c).exists() for c in ("arm", "sensor")):
            failed = [b for b in buses if b.proc.poll() is not None]
            if failed or time.monotonic() > end:
                for b in failed:
                    b.returncode = b.proc.returncode
                user_error = any(b.returncode == 2 for b in failed)
                return UpResult(2 if user_error else 1, message="the bus processes did not start: " + "; ".join(
                    f"{b.name}: {b.last_error() or 'no output'}" for b in (failed or buses)))
            time.sleep(0.01)
        common = ["--scenario", scenario_arg, *[arg for item in overrides for arg in ("--set", item)]]
        nodes = spawn_devices(sup, s, plant_name, common, hardware, False, logdir, gate)

        def keep_going() -> bool:
            nonlocal failure
            child = sup.reap()
            if child is not None and not child.expected_exit:
                failure = child
            return failure is None and not stop

        not_ready = wait_all_ready(gate, ready_timeout, keep_going)
        if failure is None and not stop and not not_ready:
            gate.release(time.monotonic(), duration if duration is not None else 1e9)
            echo(f"hil up: the arm of {s.name} is up with no master: joints {', '.join(map(str, s.joints.node_ids))} "
                 f"on bus 'arm' (python-can interface 'hil', channel 'arm'), pre-operational"
                 + (f", for {duration:g} s" if duration is not None else ", until Ctrl-C"))
            end = math.inf if duration is None else time.monotonic() + duration
            while not stop and time.monotonic() < end:
                child = sup.reap()
                if child is not None and not child.expected_exit:
                    failure = child
                    break
                if child is None:
                    time.sleep(0.02)
        sup.stop(nodes)
        sup.stop(buses)
        if failure is None and not_ready and not stop:
            return UpResult(1, message=f"not ready within {ready_timeout:g} s: {', '.join(not_ready)}")
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        sup.stop([child for child in sup.children if child.returncode is None], timeout=2.0)
        plant.close()
        gate.close()
    if failure is not None:
        return UpResult(1, message=failure.exit_message())
    return UpResult(0, message="")
