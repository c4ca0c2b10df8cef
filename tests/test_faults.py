"""Fault injection: the rules, the medium's error frames and drops, and what they do to a run."""

import dataclasses
import json
import subprocess
import sys
import threading
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import scenario
from hil.core.faults import ERROR_FRAME_BITS, FaultError, FaultInjector, parse_rule
from hil.core.medium import Medium
from hil.core.timing import frame_bits
from hil.logs.mcaplog import read_log
from hil.sim.run import simulate

BITRATE = 500_000


def frame(ident, data=b"\x01\x02"):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


def test_rules_are_read_with_ranges_and_wildcards():
    rule = parse_rule("error:0x181-0x183,0x080,10:0.25")
    assert rule.kind == "error" and rule.probability == 0.25 and rule.ids == {0x181, 0x182, 0x183, 0x80, 10}
    assert rule.matches(frame(0x182)) and not rule.matches(frame(0x184))
    assert parse_rule("drop:*:1").ids is None and parse_rule("drop:*:1").matches(frame(0x7FF))


def test_a_rule_may_apply_in_a_time_window_of_task_time():
    rule = parse_rule("drop:0x183,0x703:1@2-2.5")
    assert rule.window == (2.0, 2.5) and rule.ids == {0x183, 0x703}
    sim = FaultInjector([rule])  # the simulator's time is task time
    assert [sim.drops(frame(0x183), t) for t in (1.99, 2.0, 2.49, 2.5)] == [False, True, True, False]
    live = FaultInjector([rule], task_zero=None)  # a live bus before hil up's start signal: not yet
    assert not live.drops(frame(0x183), 1e6)
    live.task_zero = 1000.0  # task time 0 on the bus's clock
    assert not live.drops(frame(0x183), 1001.0) and live.drops(frame(0x183), 1002.1)


@pytest.mark.parametrize("spec, message", [
    ("error:*", "expected KIND:IDS:PROBABILITY"),
    ("flip:*:0.1", "unknown kind 'flip'"),
    ("error:0x18g:0.1", "'0x18g' is not an identifier"),
    ("error:0x200-0x100:0.1", "ends before it starts"),
    ("error:0x0-0x1FFFFFFF:0.1", "spans more than 2048"),
    ("error:0x20000000:0.1", "out of range"),
    ("error:*:0", "probability must be in (0, 1]"),
    ("error:*:1.5", "probability must be in (0, 1]"),
    ("error:*:often", "'often' is not a number"),
    ("drop:*:1@2", "expected @START-END"),
    ("drop:*:1@3-2", "with END after START"),
    ("drop:*:1@a-b", "expected @START-END"),
])
def test_bad_rules_say_what_is_wrong(spec, message):
    with pytest.raises(FaultError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_rule(spec)


class FailFirst(FaultInjector):
    """Errors on the first `count` transmissions of frames with `ident`, at bit `at`."""

    def __init__(self, ident, count, at=20):
        super().__init__([])
        self.ident, self.count, self.at = ident, count, at

    def error_bits(self, msg, bits, now):
        if msg.arbitration_id == self.ident and self.count > 0:
            self.count -= 1
            return self.at + ERROR_FRAME_BITS
        return None


def run_medium(medium, submissions, until=1.0):
    """Submit (time, frame) in order, run the medium as the simulator does; (end time, id) delivered."""
    delivered, pending, t = [], sorted(submissions, key=lambda s: s[0]), 0.0
    while t < until:
        while pending and pending[0][0] <= t:
            medium.submit(*pending.pop(0))
        got = medium.finish(t)
        if got is not None:
            delivered.append((got[0].timestamp, got[0].arbitration_id))
        medium.try_start(t)
        t = min(medium.next_event(), pending[0][0] if pending else float("inf"), until)
        if t == float("inf"):
            break
    return delivered


def test_an_error_holds_the_bus_for_the_error_frame_then_the_frame_is_retransmitted():
    medium = Medium("arm", BITRATE, FailFirst(0x181, count=2, at=20))
    f = frame(0x181, bytes(8))
    delivered = run_medium(medium, [(0.0, f)])
    attempt = (20 + ERROR_FRAME_BITS) / BITRATE
    assert delivered == [(pytest.approx(2 * attempt + frame_bits(f) / BITRATE), 0x181)]  # once, after two failures
    assert medium.stats.error_frames == 2 and medium.stats.errors_per_id == {0x181: 2}
    assert medium.stats.frames == 1 and medium.stats.per_id == {0x181: 1}
    assert medium.stats.busy_time == pytest.approx(2 * attempt + frame_bits(f) / BITRATE)


def test_a_retransmission_arbitrates_again_against_what_came_meanwhile():
    medium = Medium("arm", BITRATE, FailFirst(0x201, count=1, at=40))
    delivered = run_medium(medium, [(0.0, frame(0x201)), (10e-6, frame(0x181)), (10e-6, frame(0x701))])
    assert [ident for _, ident in delivered] == [0x181, 0x201, 0x701]  # the lower id wins the retry's arbitration


def test_a_dropped_frame_never_reaches_the_wire():
    medium = Medium("arm", BITRATE, FaultInjector([parse_rule("drop:0x181:1")]))
    delivered = run_medium(medium, [(0.0, frame(0x181)), (0.0, frame(0x182))])
    assert [ident for _, ident in delivered] == [0x182]
    assert medium.stats.dropped_per_id == {0x181: 1} and medium.stats.faults_summary()["dropped"] == 1


def test_the_draws_follow_the_seed():
    def draws(seed):
        injector = FaultInjector([parse_rule("error:*:0.3"), parse_rule("drop:*:0.3")], seed)
        return [(injector.drops(frame(0x181), 0.0), injector.error_bits(frame(0x181), 100, 0.0)) for _ in range(200)]

    assert draws("0:arm") == draws("0:arm") and draws("0:arm") != draws("1:arm")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.01), st.integers(1, 0x7FF), st.integers(0, 8)), min_size=1, max_size=30),
       st.floats(0.0, 0.7), st.integers(0, 1000))
def test_with_errors_every_frame_is_delivered_once_or_lost_to_bus_off_one_at_a_time(frames, p, seed):
    injector = FaultInjector([parse_rule(f"error:*:{p}")] if p > 0 else [], seed)
    medium = Medium("arm", BITRATE, injector)  # (one sending node: every frame's sender is None)
    starts = []
    original_try_start = medium.try_start

    def try_start(now, back_to_back=False):
        started = original_try_start(now, back_to_back)
        if started:
            starts.append((medium.current[0], medium.current[1]))
        return started

    medium.try_start = try_start
    delivered = run_medium(medium, [(t, frame(ident, bytes(n))) for t, ident, n in frames], until=10.0)
    lost = medium.stats.lost_bus_off_per_id
    assert sorted([ident for _, ident in delivered] + list(lost.elements())) == sorted(ident for _, ident, _ in frames)
    assert len(starts) == len(delivered) + medium.stats.error_frames
    assert all(a[1] <= b[0] + 1e-15 for a, b in zip(starts, starts[1:]))  # one frame or error frame at a time


def with_faults(s, faults):
    return dataclasses.replace(s, arm_bus=dataclasses.replace(s.arm_bus, faults=faults))


def test_a_simulated_run_with_faults_is_reproducible_and_reports_them():
    s = with_faults(scenario.load("paper-robot"), ["error:*:0.05"])
    first, again = (simulate(s, "force", "E", 1200.0, 1.0) for _ in range(2))
    assert first.metrics == again.metrics and first.choices == again.choices
    faults = first.metrics["injected_faults"]["arm"]
    assert faults["rules"] == ["error:*:0.05"] and faults["error_frames"] > 0 and faults["dropped"] == 0
    other = simulate(s, "force", "E", 1200.0, 1.0, seed=1)
    assert other.metrics["injected_faults"]["arm"]["errors_per_id"] != faults["errors_per_id"]
    assert "injected_faults" not in simulate(scenario.load("paper-robot"), "line", "E", 600.0, 0.5).metrics


def test_the_master_re_enables_joints_whose_answers_were_lost():
    """Half the joints' state frames dropped: the bring-up's answers get lost, and the master sends
    the missing steps again until every joint reports operation enabled."""
    s = with_faults(scenario.load("paper-robot"), ["drop:0x181-0x187:0.5"])
    result = simulate(s, "force", "E", 1200.0, 1.0)
    assert result.metrics["fault"] is None and result.metrics["achieved_rate"] > 1100
    assert result.metrics["injected_faults"]["arm"]["dropped"] > 0


def test_a_scenario_with_a_bad_fault_rule_is_refused(tmp_path):
    text = scenario.resolve("paper-robot").read_text().replace(
        "[bus.arm]\nbitrate = 500000", '[bus.arm]\nbitrate = 500000\nfaults = ["error:*:2"]')
    path = tmp_path / "bad.toml"
    path.write_text(text.replace('urdf = "paper_arm7.urdf"', f'urdf = "{scenario.MODEL_DIR / "paper_arm7.urdf"}"'))
    with pytest.raises(scenario.ScenarioError, match=r"bus.arm.faults\[0\]: fault 'error:\*:2': probability"):
        scenario.load(path)
    done = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "--scenario", str(path)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "bus.arm.faults[0]" in done.stderr and "Traceback" not in done.stderr


def test_a_bad_fault_option_is_refused():
    done = subprocess.run([sys.executable, "-m", "hil.cli", "bus", "--fault", "drop:*"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "expected KIND:IDS:PROBABILITY" in done.stderr


def test_the_emulated_bus_drops_and_errors_frames_for_its_clients(bus_dir):
    from hil.live.busserver import BusServer

    server = BusServer("f", BITRATE, faults=FaultInjector([parse_rule("drop:0x123:1"),
                                                           parse_rule("error:0x124:0.5")], "0:f"))
    server.open()
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="f") as sender, can.Bus(interface="hil", channel="f") as receiver:
            time.sleep(0.1)
            for _ in range(20):
                sender.send(frame(0x123))
                sender.send(frame(0x124))
                time.sleep(0.002)
            got = []
            end = time.monotonic() + 1.0
            while len(got) < 20 and time.monotonic() < end:
                msg = receiver.recv(0.1)
                if msg is not None:
                    got.append(msg.arbitration_id)
    finally:
        server.stop()
        thread.join(2)
        server.close()
    assert got == [0x124] * 20  # every 0x124 once, retransmitted where it failed; no 0x123
    stats = server.stats()["injected_faults"]
    assert stats["dropped_per_id"] == {"0x123": 20} and stats["errors_per_id"]["0x124"] > 0
    json.dumps(stats)  # goes to the bus's statistics file


def test_hil_up_injects_the_faults_it_is_given(bus_dir, tmp_path):
    out = tmp_path / "run"
    # joint 1's heartbeats (every 0.1 s) for 0.15 s: one or two lost, a gap of at most 0.25 s, under the
    # master's 0.35 s timeout with room for a stall of the machine
    rules = ["error:*:0.05", "drop:0x181-0x187:0.1", "drop:0x701:1@0.2-0.35"]
    done = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--duration", "1", "--task", "line",
                           *[arg for rule in rules for arg in ("--fault", rule)], "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    arm = metrics["injected_faults"]["arm"]
    assert arm["rules"] == rules
    assert 1 <= arm["dropped_per_id"]["0x701"] <= 2  # in the window of task time only (else: heartbeat lost)
    assert arm["error_frames"] > 0 and arm["dropped"] > 0 and "sensor" not in metrics["injected_faults"]
    assert metrics["fault"] is None and all(n > 0 for n in metrics["commands_per_joint"])
    assert f"injecting faults: {', '.join(rules)} (seed 0)" in (out / "logs" / "bus-arm.log").read_text()
    meta = read_log(out / "log.mcap").metadata  # the master's log records the rules it ran with
    assert json.loads(meta["faults_arm"]) == rules and meta["faults_sensor"] == "[]"


def test_the_master_knows_which_commands_were_answered():
    """u_running: the answered command, or the last one sent until its answer is overdue."""
    s = scenario.load("paper-robot")
    master = simulate(s, "line", "F", 600.0, 0.2).nodes.master  # (a finished master: its codec and config)
    master.u_answered[:] = 0.0
    master.u_sent[:] = 0.0
    master._unanswered = [None] * 7
    master.u_sent[3] = 0.5
    master._unanswered[3] = (0.5, 1.0 + master.config.answer_timeout)
    assert master.u_running(1.0)[3] == 0.5  # its answer may still come
    assert master.u_running(1.0 + 2 * master.config.answer_timeout)[3] == 0.0  # overdue: taken as lost
    master.on_frame(1.001, master.codec.state(3, 0x27, 0.0, 0.0))  # the answer comes
    assert master.u_answered[3] == 0.5 and master.u_running(5.0)[3] == 0.5
    unanswered = dataclasses.replace(s, joints=dataclasses.replace(s.joints, respond=False))
    quiet = simulate(unanswered, "line", "F", 600.0, 0.2).nodes.master
    assert quiet.u_running(10.0) is quiet.u_sent  # joints that do not answer: as E


@pytest.mark.parametrize("faults, e_stable, f_stable", [
    ([], True, True),
    (["drop:0x201-0x207:0.3"], False, True),  # lost commands: F sends them again
])
def test_scheme_f_rides_out_lost_commands_that_e_does_not(faults, e_stable, f_stable):
    s = with_faults(scenario.load("paper-sim"), faults)
    e, f = (simulate(s, "force", scheme, 200.0) for scheme in ("E", "F"))
    assert (e.metrics["stable"], f.metrics["stable"]) == (e_stable, f_stable)
    if not faults:
        assert [c[:3] for c in e.choices] == [c[:3] for c in f.choices]  # nothing lost: the same choices


def test_a_node_whose_frames_keep_failing_goes_bus_off_and_comes_back():
    """Every transmission of 0x181 fails: after 32 failures (+8 each, above 255) its node is bus-off,
    its waiting frames are lost, what it sends during 128 x 11 bit times is lost, then it sends again.
    Another node's frames go on meanwhile."""
    medium = Medium("arm", BITRATE, FaultInjector([parse_rule("error:0x181:1")]))
    joint, other = object(), object()
    attempt_end = []
    t = 0.0
    medium.submit(t, frame(0x181), joint)
    medium.submit(t, frame(0x182), joint)  # waiting behind it, same node
    medium.submit(t, frame(0x201), other)
    delivered = []
    while medium.stats.bus_off == 0:
        medium.try_start(t)
        t = medium.next_event()
        attempt_end.append(t)
        got = medium.finish(t)
        if got:
            delivered.append(got[0].arbitration_id)
    assert medium.stats.error_frames == 32 and medium.stats.lost_bus_off_per_id == {0x181: 1, 0x182: 1}
    medium.submit(t, frame(0x182), joint)  # sent while bus-off: lost
    assert medium.stats.lost_bus_off_per_id[0x182] == 2
    medium.try_start(t)
    while medium.current is not None:  # the other node's frame still goes out
        t = medium.next_event()
        if (got := medium.finish(t)) is not None:
            delivered.append(got[0].arbitration_id)
    assert delivered == [0x201]
    back = attempt_end[-1] + 128 * 11 / BITRATE
    medium.submit(back, frame(0x182), joint)  # recovered: counter 0, sends again
    assert medium.try_start(back) and not medium.failing
    got = medium.finish(medium.next_event())
    assert got[0].arbitration_id == 0x182 and got[0].timestamp == pytest.approx(back + frame_bits(got[0]) / BITRATE)
    assert medium.stats.faults_summary()["bus_off"] == 1 and medium.stats.faults_summary()["lost_bus_off"] == 3


def test_a_log_of_a_run_with_faults_says_so_in_its_report(tmp_path):
    from hil.logs.report import report

    s = with_faults(scenario.load("paper-robot"), ["error:*:0.05"])
    simulate(s, "line", "E", 600.0, 0.3, log_path=tmp_path / "log.mcap")
    metrics, _ = report(tmp_path / "log.mcap", tmp_path / "report")
    assert metrics["injected_faults"] == {"arm": ["error:*:0.05"]}
    simulate(scenario.load("paper-robot"), "line", "E", 600.0, 0.3, log_path=tmp_path / "clean.mcap")
    assert report(tmp_path / "clean.mcap", tmp_path / "clean")[0]["injected_faults"] == {}


@pytest.mark.parametrize("silent, fault", [(0.2, None), (0.5, "heartbeat lost from joint(s) 3")])
def test_a_joint_silent_for_longer_than_the_heartbeat_timeout_stops_the_arm(silent, fault):
    """Joint 3's answers and heartbeats dropped from t = 1 s for `silent` s: the master's 0.35 s
    heartbeat timeout rides out 0.2 s and stops the arm after 0.5 s."""
    s = with_faults(scenario.load("paper-robot"), [f"drop:0x183,0x703:1@1-{1 + silent}"])
    result = simulate(s, "line", "E", 450.0, 2.0)
    assert result.metrics["fault"] == fault
    if fault:
        assert any("stopping the arm: heartbeat lost from joint(s) 3" in e for e in result.metrics["events"])


def test_hil_sweep_takes_fault_rules_for_every_run(tmp_path):
    done = subprocess.run([sys.executable, "-m", "hil.cli", "sweep", "--scenario", "paper-sim", "--task", "force",
                           "--schemes", "E,F", "--rates", "200", "--fault", "drop:0x201-0x207:0.3",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rows = (tmp_path / "results.csv").read_text().splitlines()
    stable = {row.split(",")[1]: row.split(",")[5] for row in rows[1:]}
    assert stable == {"E": "false", "F": "true"}  # as test_scheme_f_rides_out_lost_commands_that_e_does_not
