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
from hil.results.files import write_metrics
from hil.results.metrics import is_stable
from master.schedulers import make_scheduler

HIL = [sys.executable, "-m", "hil.cli"]


def unprefixed(line: str) -> str:
    """A child's error line as quoted in this process's own (which has the `hil: error:` prefix once)."""
    return line[len("hil: error:"):].lstrip() if line.startswith("hil: error:") else line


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
            said = f": {unprefixed(last)}" if last.startswith("hil: error:") or "Error" in last else ""
            return f"{self.name} exited with code {code} (killed by {name}){said}"
        return f"{self.name} exited with code {code}: {unprefixed(last) or 'no output'}"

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
                owner = _lock_owner(fd)
                raise BusClaimed(f"the emulated bus {channel!r} is in use by another hil up"
                                 + (f" (pid {owner})" if owner else "") + f": {path} is locked") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except BaseException:
        for fd in fds:
            os.close(fd)
        raise
    return fds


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


def _lock_owner(fd: int, wait: float = 0.2) -> str:
    """The pid the holder of a bus lock wrote into it: the holder writes it just after taking the
    lock, so a claim that lost the race by microseconds waits for it, at most `wait` s ("" then)."""
    end = time.monotonic() + wait
    while True:
        owner = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if owner or time.monotonic() >= end:
            return owner
        time.sleep(0.002)


@dataclass
class ArmRunResult:
    exit_code: int
    metrics: dict = field(default_factory=dict)
    message: str = ""


class RunWatch:
    """What ends a run before its time: SIGINT or SIGTERM (`stopped`), or a child that exits unasked
    (`failure`). A context: the signal handlers are this run's inside it."""

    def __init__(self, supervisor: Supervisor) -> None:
        self.supervisor = supervisor
        self.stopped = False
        self.failure: Child | None = None
        self._previous_sigint = None

    def __enter__(self) -> RunWatch:
        self._previous_sigint = signal.getsignal(signal.SIGINT)
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        signal.signal(signal.SIGINT, self._previous_sigint)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def _on_signal(self, signum, frame) -> None:
        self.stopped = True

    def keep_going(self) -> bool:
        """Reap a child that exited (one that exited unasked is the failure); False once the run
        must stop."""
        child = self.supervisor.reap()
        if child is not None and not child.expected_exit:
            self.failure = child
        return self.failure is None and not self.stopped


def spawn_buses(supervisor: Supervisor, scenario: Scenario, out: Path, hardware: list[str], bridge: str | None,
                logdir: Path, gate: StartGate) -> list[Child]:
    """The two bus processes, arm and sensor, each with its injected faults and statistics file; the
    arm bus mirrored onto `bridge` if given."""
    return [supervisor.spawn(f"bus-{channel}", ["bus", "--channel", channel, "--bitrate", str(section.bitrate),
                                                "--stats", str(out / f"bus-{channel}.json"), *hardware,
                                                *_fault_args(scenario, section),
                                                *(["--bridge", bridge] if bridge and channel == "arm" else [])],
                             logdir, gate)
            for channel, section in (("arm", scenario.arm_bus), ("sensor", scenario.sensor_bus))]


def wait_for_bus_sockets(buses: list[Child], timeout: float) -> tuple[bool, list[Child]]:
    """Wait until the bus processes have opened their sockets: (True, []) once they have, (False, the
    bus processes that exited, their return codes set) as soon as one exits, (False, []) after
    `timeout` s."""
    end = time.monotonic() + timeout
    while not all(socket_path(channel).exists() for channel in ("arm", "sensor")):
        failed = [bus for bus in buses if bus.proc.poll() is not None]
        if failed:
            for bus in failed:
                bus.returncode = bus.proc.returncode
            return False, failed
        if time.monotonic() > end:
            return False, []
        time.sleep(0.01)
    return True, []


def scenario_args(scenario_arg: str, overrides: tuple[str, ...]) -> list[str]:
    """The arguments that make a child load the scenario as this run has it."""
    return ["--scenario", scenario_arg, *[arg for item in overrides for arg in ("--set", item)]]


def hardware_args(priority: str, poll_idle: bool) -> list[str]:
    """The emulated hardware's scheduling arguments (hil.live.realtime)."""
    return ["--priority", priority, *(["--poll-idle"] if poll_idle else [])]


def run_arm(scenario: Scenario, scenario_arg: str, task: str, scheme: str, rate: float, duration: float | None,
            out: Path, startup: float = 1.0, echo=print, bridge: str | None = None, priority: str = "realtime",
            pin_master: bool = True, ready_timeout: float = 120.0, poll_idle: bool = False,
            overrides: tuple[str, ...] = ()) -> ArmRunResult:
    """Run the arm with the project's master; return the exit code and the metrics (also written to
    out/metrics.json).

    `scenario` is the scenario as run; `overrides` (`--set SECTION.KEY=VALUE` texts) are handed to
    every child that loads it, so that they all run the same. `startup`: seconds from the moment
    every process is ready (hil.live.startgate) to task time 0, for the master's boot-up and enable
    sequence; `ready_timeout`: how long processes may take to be ready; `priority` and `poll_idle`:
    the emulated hardware's scheduling (hil.live.realtime).

    Exit code 2 (nothing started, nothing written): the buses are taken (another `hil up`, or a
    `hil bus` on them). 1: a runtime fault, named in metrics.json's `fault` (written whenever the
    processes were started)."""
    codec = arm_codec(scenario)
    check_rate(scenario, codec, rate)
    task_model = make_task(scenario, task)
    duration = scenario.task.duration if duration is None else duration
    sync = make_scheduler(scheme, len(scenario.joints.node_ids)).synchronized
    try:  # before anything is written: a second hil up must not touch the first one's files
        claim = claim_buses(("arm", "sensor"))
    except BusClaimed as exc:
        return ArmRunResult(2, message=str(exc))
    try:
        for channel in ("arm", "sensor"):
            if bus_running(channel):
                return ArmRunResult(2, message=f"an emulated bus {channel!r} is already running on "
                                               f"{socket_path(channel)} (another hil up, or a hil bus?)")
        return ArmRun(scenario, scenario_arg, task, task_model, scheme, rate, duration, out, startup, echo, bridge,
                      priority, pin_master, ready_timeout, poll_idle, overrides, sync, claim).run()
    finally:
        for fd in claim:
            os.close(fd)


class ArmRun:
    """One run of `run_arm` on claimed buses: spawn the processes, start the task through the start
    gate, supervise the run, stop every process, write the metrics."""

    def __init__(self, scenario: Scenario, scenario_arg: str, task: str, task_model, scheme: str, rate: float,
                 duration: float, out: Path, startup: float, echo, bridge: str | None, priority: str,
                 pin_master: bool, ready_timeout: float, poll_idle: bool, overrides: tuple[str, ...], sync: bool,
                 claim: list[int]) -> None:
        self.scenario, self.scenario_arg = scenario, scenario_arg
        self.task, self.task_model, self.scheme, self.rate, self.duration = task, task_model, scheme, rate, duration
        self.out, self.startup, self.echo, self.bridge = out, startup, echo, bridge
        self.priority, self.poll_idle, self.pin_master = priority, poll_idle, pin_master
        self.ready_timeout, self.overrides, self.sync, self.claim = ready_timeout, overrides, sync, claim
        self.recorder: TruthRecorder | None = None
        self.accumulator: TruthAccumulator | None = None
        self.master: Child | None = None
        self.buses: list[Child] = []
        self.nodes: list[Child] = []
        self.gone: list[Child] = []  # children that exited unasked, in the order seen
        self.cpu_marks: list = []  # CPU snapshots at task time 0 and just before the task's end
        self.epoch = 0.0

    def run(self) -> ArmRunResult:
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        self.logdir = out / "logs"
        self.logdir.mkdir(exist_ok=True)
        self.plant_name = f"canarm-hil-{os.getpid()}"
        self.plant = SharedPlant(self.plant_name, len(self.scenario.joints.node_ids), create=True)
        self.supervisor = Supervisor(self.echo, keep_fds=self.claim)
        # CPU placement waits until just before the task: start-up (imports, bring-up) uses every core
        self.placement = master_cpu_split() if self.pin_master else None
        previous_cpus = os.sched_getaffinity(0) if self.placement else None
        self.watch = RunWatch(self.supervisor)
        self.gate = StartGate()
        try:
            with self.watch:
                ended = self._spawn() or self._start_task()
                if ended is not None:
                    return ended
                self._supervise()
                self._stop_processes()
        finally:
            if previous_cpus:
                pin(0, previous_cpus)
            if self.recorder is not None:
                self.recorder.stop()
            # what still runs after a failure: asked to stop (a bus then removes its socket), killed if it does not
            self.supervisor.stop([child for child in self.supervisor.children if child.returncode is None],
                                 timeout=2.0)
            self.plant.close()
            self.gate.close()
        return self._results()

    def _ended_early(self, code: int, message: str, process: Child | None = None) -> ArmRunResult:
        """A run that ended before its task: metrics.json names why (unless the user must fix it, 2)."""
        if code != 2:
            write_metrics(self.out / "metrics.json", {
                "task": self.task, "scheme": self.scheme.upper(), "rate": self.rate, "duration": self.duration,
                "scenario": self.scenario.name, "runtime": "live", "stable": False, "fault": message,
                "fault_process": process.name if process else None}, nan_as_null=True)
        return ArmRunResult(code, message=message)

    def _spawn(self) -> ArmRunResult | None:
        """The buses (awaited until their sockets are open), the joints, the sensor and the master;
        the run's end if the buses did not start."""
        scenario, supervisor, out, logdir, gate = self.scenario, self.supervisor, self.out, self.logdir, self.gate
        self.echo(f"hil up: {self.task} task, scheme {self.scheme}, {self.rate:g} msg/s for {self.duration:g} s "
                  f"(scenario {scenario.name})")
        hardware = hardware_args(self.priority, self.poll_idle)
        self.t_launch = time.monotonic()
        self.buses = spawn_buses(supervisor, scenario, out, hardware, self.bridge, logdir, gate)
        opened, failed = wait_for_bus_sockets(self.buses, self.ready_timeout)
        if failed:
            user_error = any(bus.returncode == 2 for bus in failed)  # e.g. a --bridge that cannot be opened
            return self._ended_early(2 if user_error else 1, "the bus processes did not start: " + "; ".join(
                bus.exit_message() for bus in failed), failed[0])
        if not opened:
            return self._ended_early(1, f"the bus processes did not open their sockets within "
                                        f"{self.ready_timeout:g} s: " + "; ".join(
                                            f"{bus.name}: {bus.last_error() or 'no output'}" for bus in self.buses))
        common = scenario_args(self.scenario_arg, self.overrides)
        self.nodes = spawn_devices(supervisor, scenario, self.plant_name, common, hardware, self.sync, logdir, gate)
        self.master = supervisor.spawn("master", [
            "master", *common, "--task", self.task, "--scheme", self.scheme, "--rate", repr(self.rate),
            "--duration", repr(self.duration), "--out", str(out), "--channel", "arm", "--sensor-channel", "sensor",
            *_fault_overrides(scenario)], logdir, gate)
        return None

    def _start_task(self) -> ArmRunResult | None:
        """Every process sets itself up (imports, models, buses), then task time 0 is fixed `startup`
        s ahead and sent to all; the truth recorder starts. The run's end if a process died, the
        user interrupted or a process was not ready in time."""
        watch, supervisor = self.watch, self.supervisor
        not_ready = wait_all_ready(self.gate, self.ready_timeout, watch.keep_going)
        if watch.failure is not None or watch.stopped or not_ready:
            supervisor.stop(supervisor.children)
            if watch.failure is not None:
                return self._ended_early(1, watch.failure.fault(), watch.failure)
            if watch.stopped:
                return self._ended_early(130, "interrupted before the task started")
            return self._ended_early(1, f"not ready within {self.ready_timeout:g} s: {', '.join(not_ready)}")
        self.epoch = epoch = time.monotonic() + self.startup
        self.gate.release(epoch, self.duration)
        self.echo(f"  every process is ready ({time.monotonic() - self.t_launch:.1f} s after launch); "
                  f"the task starts in {self.startup:g} s")
        end = time.monotonic() + 10
        while not self.plant.published() and time.monotonic() < end:
            time.sleep(0.01)
        # the truth is evaluated as the run goes: its RMSD's sums are kept, not every segment
        scenario = self.scenario
        self.accumulator = TruthAccumulator(arm_model(scenario), self.task_model, surface(scenario),
                                            scenario.stability.settle)
        self.recorder = TruthRecorder(self.plant, sample_period=scenario.sample_period,
                                      on_samples=self.accumulator.add, clock=lambda: time.monotonic() - epoch)
        self.recorder.start()
        return None

    def _supervise(self) -> None:
        """Until the master exits: the CPUs placed just before the task, a CPU snapshot at task time 0
        and just before the end (the master's helpers end with it), the progress every second; on
        Ctrl-C the master is interrupted, on a child's death the run stops."""
        master, supervisor, watch, duration = self.master, self.supervisor, self.watch, self.duration
        last_report = time.monotonic()
        cpu_end = duration - min(0.1, duration / 10)
        while master.returncode is None:
            t = time.monotonic() - self.epoch
            if self.placement is not None and t >= -0.25:
                _place(supervisor, master, self.placement, self.echo)
                self.placement = None
            if len(self.cpu_marks) < 2 and t >= (0.0 if not self.cpu_marks else cpu_end):
                self.cpu_marks.append(supervisor.cpu_snapshot())
            if watch.stopped:
                self.echo("hil up: interrupted: stopping the arm")
                supervisor.signal(master, signal.SIGINT)
                supervisor.wait_for(master, 5.0)
                break
            child = supervisor.reap()
            if child is not None and child is not master and not child.expected_exit:
                watch.failure = child
                break
            if child is None:
                time.sleep(0.02)
            if time.monotonic() - last_report > 1.0:
                last_report = time.monotonic()
                t = time.monotonic() - self.epoch
                if t > 0:
                    self.echo(f"  t = {min(t, duration):5.1f} s  ({self.recorder.segments} joint motion segments "
                              f"recorded)")

    def _stop_processes(self) -> None:
        """After the master: the truth finished at the run's end, the other children stopped (who
        died unasked noted first)."""
        supervisor, master, failure = self.supervisor, self.master, self.watch.failure
        if failure is not None:
            self.gone.append(failure)
            # a bus gone: the master finds it lost and stops the arm itself (its fault names the bus)
            if not (failure.name.startswith("bus-") and supervisor.wait_for(master, 2.0)):
                supervisor.signal(master, signal.SIGINT)
                supervisor.wait_for(master, 5.0)
        self.recorder.stop()
        self.recorder.finish(min(self.duration, time.monotonic() - self.epoch))
        self.gone += supervisor.collect()  # before the rest are stopped: who else died unasked (a bus, then its joints)
        supervisor.stop(self.nodes)
        supervisor.stop(self.buses)
        supervisor.wait_helpers()

    def _results(self) -> ArmRunResult:
        """metrics.json, with the run's fault: the process that died first (a bus before the
        processes on it), the truth recorder's error, the master's; and the exit code."""
        master, recorder, interrupted, rate = self.master, self.recorder, self.watch.stopped, self.rate
        gone = self.gone
        # the cause of a failed run: a bus process that died before the processes on it
        cause = next((child for child in gone if child.name.startswith("bus-")), gone[0] if gone else None)
        # (no samples where a joint never published its state: no truth)
        metrics = _metrics(self.scenario, self.task, self.scheme, rate, self.duration, self.out,
                           self.accumulator.rmsd(), self.accumulator.n, self.supervisor, self.cpu_marks)
        metrics["master_fault"] = metrics["fault"]  # the master's own (master.json)
        metrics["fault_process"] = None
        if cause is not None:
            metrics["fault"], metrics["fault_process"] = cause.fault(), cause.name
        elif metrics["fault"] is None and recorder.error is not None:
            metrics["fault"] = recorder.error
        elif metrics["fault"] is None and master.returncode not in (0, None) and not interrupted:
            metrics["fault"] = master.exit_message()
        metrics["stable"] = bool(metrics["stable"] and metrics["fault"] is None)
        write_metrics(self.out / "metrics.json", metrics, nan_as_null=True)
        if cause is not None:
            return ArmRunResult(1, metrics, cause.exit_message())
        if recorder.error is not None:
            return ArmRunResult(1, metrics, recorder.error)
        code = 0 if master.returncode == 0 and not interrupted else (130 if interrupted else 1)
        if master.returncode not in (0, None) and not interrupted:
            return ArmRunResult(code, metrics, master.exit_message())
        late = late_start(metrics, rate)
        if late and not interrupted:
            return ArmRunResult(1, metrics, late)
        return ArmRunResult(code, metrics, "interrupted" if interrupted else "")


def _fault_args(scenario: Scenario, section) -> list[str]:
    """`hil bus` arguments for a bus section's injected faults, drawn from the scenario's seed."""
    if not section.faults:
        return []
    return [arg for spec in section.faults for arg in ("--fault", spec)] + ["--seed", str(scenario.seed)]


def _fault_overrides(scenario: Scenario) -> list[str]:
    """`--set` arguments that give the master the buses' fault rules as run (`hil up --fault` adds
    to the file's), so that its log's metadata records them."""
    return [arg for name in ("arm_bus", "sensor_bus") if getattr(scenario, name).faults
            for arg in ("--set", f"{name}.faults={json.dumps(getattr(scenario, name).faults)}")]


def late_start(metrics: dict, rate: float) -> str:
    """Why a run did not run the task from t = 0 (the master entered its run phase late), or "".
    A master that entered it in time but stalled over its first slots skipped them, as it would
    any other slots of a stall (`skipped_slots`): its task still started at 0."""
    start = metrics.get("task_start")
    if metrics.get("fault") is None and (start is None or start > 2.0 / rate):
        if start is None:
            return "the master never reached its run phase in the task's time (give a longer --startup)"
        return (f"the master's task started at t = {start:.3f} s, not 0: it ran that much behind the "
                f"emulated world and the truth (give a longer --startup)")
    return ""


def _place(supervisor: Supervisor, master: Child, placement: tuple[set[int], set[int]], echo) -> None:
    """The master on its own CPU, every other child and this process on the rest."""
    hardware, own = placement
    moved = pin(master.proc.pid, own)
    for child in supervisor.children:
        if child is not master and child.returncode is None:
            moved = pin(child.proc.pid, hardware) and moved
    for pid in supervisor.find_helpers():  # the master's log writer is not part of its control loop
        moved = pin(pid, hardware) and moved
    moved = pin(0, hardware) and moved
    echo(f"  CPUs: master on {sorted(own)}, buses, devices, supervisor and the master's log writer on "
         f"{sorted(hardware)}"
         + ("" if moved else " (not every process could be moved)"))


def _own_cpu_percent(supervisor: Supervisor) -> float | None:
    """This process's CPU (the supervisor and its truth recorder), over the run."""
    wall = max((c.wall_s for c in supervisor.children), default=0.0)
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


def _report(out: Path, name: str) -> dict:
    """A process's JSON report in `out` (master.json, bus-arm.json, ...); {} where it wrote none."""
    path = out / name
    return json.loads(path.read_text()) if path.exists() else {}


def _lifetime_cpu_percent(supervisor: Supervisor) -> dict[str, float | None]:
    """CPU per process, % of one core, over each one's whole life (this process as "supervisor")."""
    return {**{c.name: round(100 * c.cpu_s / c.wall_s, 1) if c.wall_s else None for c in supervisor.children},
            "supervisor": _own_cpu_percent(supervisor)}


def _metrics(scenario: Scenario, task: str, scheme: str, rate: float, duration: float, out: Path, truth: dict,
             samples: int, supervisor: Supervisor, cpu_marks=()) -> dict:
    """`truth`: the RMSDs (hil.results.metrics.rmsd's, or TruthAccumulator's) over `samples` sample times."""
    master, arm_bus, sensor_bus = _report(out, "master.json"), _report(out, "bus-arm.json"), _report(out, "bus-sensor.json")
    lifetime = _lifetime_cpu_percent(supervisor)
    metrics = {"task": task, "scheme": scheme.upper(), "rate": rate, "duration": duration, "scenario": scenario.name,
               "runtime": "live", **truth}
    threshold = getattr(scenario.stability, task)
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
        "task_start": master.get("task_start"),  # s of task time: 0 unless the master was late for the task
        "first_slot": master.get("first_slot"),  # s of task time: later than task_start after a stall there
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
        heartbeats = {"arm": arm_codec(scenario).heartbeat_ids(), "sensor": sensor_codec(scenario).heartbeat_ids()}
        metrics["lost_heartbeats"] = {name: lost_heartbeats(faults, heartbeats[name])
                                      for name, faults in injected.items()}
    return metrics


def spawn_devices(supervisor: Supervisor, scenario: Scenario, plant_name: str, common: list[str], hardware: list[str],
                  sync: bool, logdir: Path, gate: StartGate) -> list[Child]:
    """The emulated hardware's processes: one per joint on the arm bus (latching commands until SYNC
    with `sync`), and the F/T sensor on its own bus; they share the plant `plant_name`."""
    nodes = [supervisor.spawn(f"joint{nid}", ["joint", "--id", str(nid), "--plant", plant_name, *common, *hardware,
                                              *(["--sync"] if sync else []), "--channel", "arm"], logdir, gate)
             for nid in scenario.joints.node_ids]
    nodes.append(supervisor.spawn("sensor", ["sensor", "--plant", plant_name, *common, *hardware,
                                             "--channel", "sensor"], logdir, gate))
    return nodes


def lost_heartbeats(faults: dict, heartbeat_ids: set[int]) -> int:
    """Heartbeat frames (the identifiers the DBC gives them) that never reached the wire: dropped, or
    lost to their sender being bus-off (a bus's injected_faults statistics)."""
    return sum(n for key in ("dropped_per_id", "lost_bus_off_per_id")
               for ident, n in faults.get(key, {}).items() if int(ident, 16) in heartbeat_ids)


def run_arm_without_master(scenario: Scenario, scenario_arg: str, duration: float | None, out: Path, echo=print,
                           bridge: str | None = None, priority: str = "realtime", poll_idle: bool = False,
                           ready_timeout: float = 120.0, overrides: tuple[str, ...] = ()) -> ArmRunResult:
    """`hil up --master none`: the buses, the joints and the sensor, and no master, until `duration`
    s have passed (None: until Ctrl-C or SIGTERM), for a master of the user's own (the `canopen`
    package, ros2_canopen through --bridge, a PLC). The joints boot into pre-operational and wait for
    NMT; their watchdog is armed only in operational. Exit 0 at the end, 1 if a child died, 2 if the
    buses are taken (claimed as by `run_arm`)."""
    try:
        claim = claim_buses(("arm", "sensor"))
    except BusClaimed as exc:
        return ArmRunResult(2, message=str(exc))
    try:
        return _run_devices(scenario, scenario_arg, duration, out, echo, bridge, priority, poll_idle, ready_timeout,
                            overrides, claim)
    finally:
        for fd in claim:
            os.close(fd)


def _run_devices(scenario: Scenario, scenario_arg: str, duration: float | None, out: Path, echo, bridge: str | None,
                 priority: str, poll_idle: bool, ready_timeout: float, overrides: tuple[str, ...],
                 claim: list[int]) -> ArmRunResult:
    """`run_arm_without_master` on claimed buses."""
    out.mkdir(parents=True, exist_ok=True)
    logdir = out / "logs"
    logdir.mkdir(exist_ok=True)
    for channel in ("arm", "sensor"):
        if bus_running(channel):
            return ArmRunResult(2, message=f"an emulated bus {channel!r} is already running on "
                                           f"{socket_path(channel)} (another hil up?)")
    plant_name = f"canarm-hil-{os.getpid()}"
    plant = SharedPlant(plant_name, len(scenario.joints.node_ids), create=True)
    supervisor = Supervisor(echo, keep_fds=claim)
    gate = StartGate()
    watch = RunWatch(supervisor)
    try:
        with watch:
            hardware = hardware_args(priority, poll_idle)
            buses = spawn_buses(supervisor, scenario, out, hardware, bridge, logdir, gate)
            opened, failed = wait_for_bus_sockets(buses, ready_timeout)
            if not opened:
                user_error = any(bus.returncode == 2 for bus in failed)
                return ArmRunResult(2 if user_error else 1, message="the bus processes did not start: " + "; ".join(
                    f"{bus.name}: {unprefixed(bus.last_error()) or 'no output'}" for bus in (failed or buses)))
            nodes = spawn_devices(supervisor, scenario, plant_name, scenario_args(scenario_arg, overrides), hardware,
                                  False, logdir, gate)
            not_ready = wait_all_ready(gate, ready_timeout, watch.keep_going)
            if watch.failure is None and not watch.stopped and not not_ready:
                gate.release(time.monotonic(), duration if duration is not None else 1e9)
                echo(f"hil up: the arm of {scenario.name} is up with no master: joints "
                     f"{', '.join(map(str, scenario.joints.node_ids))} on bus 'arm' (python-can interface 'hil', "
                     f"channel 'arm'), pre-operational"
                     + (f", for {duration:g} s" if duration is not None else ", until Ctrl-C"))
                end = math.inf if duration is None else time.monotonic() + duration
                while watch.keep_going() and time.monotonic() < end:
                    time.sleep(0.02)
            supervisor.stop(nodes)
            supervisor.stop(buses)
            if watch.failure is None and not_ready and not watch.stopped:
                return ArmRunResult(1, message=f"not ready within {ready_timeout:g} s: {', '.join(not_ready)}")
    finally:
        supervisor.stop([child for child in supervisor.children if child.returncode is None], timeout=2.0)
        plant.close()
        gate.close()
    fault = watch.failure.exit_message() if watch.failure is not None else None
    write_metrics(out / "metrics.json", _devices_metrics(scenario, out, supervisor, fault,
                                                         watch.failure.name if watch.failure else None),
                  nan_as_null=True)
    if fault is not None:
        return ArmRunResult(1, message=fault)
    return ArmRunResult(0, message="")


def _devices_metrics(scenario: Scenario, out: Path, supervisor: Supervisor, fault: str | None,
                     fault_process: str | None) -> dict:
    """metrics.json of a run with no master: what the buses carried and each process's CPU; `fault`
    names the process that ended the run (None: it ran to its end or was stopped)."""
    arm_bus, sensor_bus = _report(out, "bus-arm.json"), _report(out, "bus-sensor.json")
    return {"scenario": scenario.name, "runtime": "live", "master": None, "fault": fault,
            "fault_process": fault_process,
            "wall_s": round(max((c.wall_s for c in supervisor.children), default=0.0), 3),
            "frames": {"arm": arm_bus.get("frames"), "sensor": sensor_bus.get("frames")},
            "timing_error_us": arm_bus.get("timing_error_us"),
            "sensor_timing_error_us": sensor_bus.get("timing_error_us"),
            "cpu_percent_lifetime": _lifetime_cpu_percent(supervisor)}
