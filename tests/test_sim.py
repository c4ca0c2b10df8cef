import numpy as np
import pytest

from hil.config import scenario
from hil.config.assemble import RateError, build_nodes, bus_capacity
from hil.core.medium import Medium
from hil.core.protocol import ArmCodec
from hil.sim.engine import Simulation
from hil.sim.run import STARTUP, simulate
from master.schedulers import SCHEMES
from master.tasks import TASKS

SIM = scenario.load("paper-sim")


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("scheme", sorted(SCHEMES))
def test_every_scheme_runs_every_task(task, scheme):
    m = simulate(SIM, task, scheme, 400, duration=0.35).metrics
    assert m["fault"] is None and m["malformed_frames"] == 0 and m["emcy"] == 0
    assert m["achieved_rate"] == pytest.approx(400, rel=0.01)
    assert np.isfinite(m["rmsd"])
    expected_sync = 140 // 8 if scheme in "CD" else 0
    assert m["sync_frames"] == pytest.approx(expected_sync, abs=1)
    assert sum(m["commands_per_joint"]) + m["sync_frames"] == 140


def test_same_scenario_and_seed_give_identical_results():
    a = simulate(SIM, "force", "E", 300, duration=0.5)
    b = simulate(SIM, "force", "E", 300, duration=0.5)
    assert a.metrics == b.metrics
    assert a.choices == b.choices
    np.testing.assert_array_equal(a.series["err"], b.series["err"])


def test_schemes_differ_in_the_papers_direction_on_the_osc_task():
    """Short version of Fig. 3: with few slots, optimized ordering tracks gamma better than sequential."""
    e = simulate(SIM, "osc", "E", 200, duration=1.0).metrics
    b = simulate(SIM, "osc", "B", 200, duration=1.0).metrics
    assert e["rmsd"] < b["rmsd"]
    assert e["commands_per_joint"][6] == max(e["commands_per_joint"])  # joint 7 carries gamma


def test_state_frames_only_master_runs_on_the_robot_scenario():
    robot = scenario.load("paper-robot")
    m = simulate(robot, "force", "E", 600, duration=0.5).metrics
    assert m["fault"] is None and m["achieved_rate"] == pytest.approx(600, rel=0.01)


def test_bus_capacity_matches_the_papers_robot():
    robot = scenario.load("paper-robot")
    capacity = bus_capacity(robot, ArmCodec(robot.joints.node_ids))
    assert 1200 <= capacity <= 1300  # "up to 1200 commands per second" with answers at 500 kbit/s
    with pytest.raises(RateError):
        build_nodes(robot, "force", "E", 1400)


def test_a_joint_that_goes_silent_stops_the_arm():
    nodes = build_nodes(SIM, "line", "B", 300, duration=2.0)
    dead = nodes.joints[2]
    alive = [n for n in nodes.all if n is not dead]
    media = [Medium("arm", SIM.arm_bus.bitrate), Medium("sensor", SIM.sensor_bus.bitrate)]
    sim = Simulation(nodes.all, media, t_start=-STARTUP, t_end=3.0, done=lambda: nodes.master.finished)
    sim.run(until=0.5)
    sim.nodes = alive  # joint 3 stops: no heartbeats, no answers
    for bus in sim.subscribers.values():
        if dead in bus:
            bus.remove(dead)
    sim.run()
    master = nodes.master
    assert master.finished and master.fault == "heartbeat lost from joint(s) 3"
    assert 0.5 + SIM.master.heartbeat_timeout - 0.1 <= sim.now <= 0.5 + SIM.master.heartbeat_timeout + 0.05
    for joint in nodes.joints:
        if joint is not dead:
            assert joint.segment.target == 0.0


def test_a_free_motion_task_gives_the_same_result_without_the_sensor():
    """The sensor is on its own bus and no free-motion law reads it, so the simulator leaves it out."""
    with_sensor = simulate(SIM, "osc", "E", 300, duration=0.5, with_sensor=True)
    without = simulate(SIM, "osc", "E", 300, duration=0.5)
    assert without.nodes.sensor is None and with_sensor.metrics["frames"]["sensor"] > 0
    # the same decisions; only the force the master last heard (logged with each choice) is missing
    assert [c._replace(force=0.0) for c in without.choices] == [c._replace(force=0.0) for c in with_sensor.choices]
    np.testing.assert_array_equal(without.series["err"], with_sensor.series["err"])
    assert simulate(SIM, "force", "E", 300, duration=0.2).nodes.sensor is not None


def test_a_singular_jacobian_stops_the_arm_with_a_fault_not_a_crash(monkeypatch):
    from hil.arm.kinematics import ArmModel

    real = ArmModel.jacobian
    calls = {"n": 0}

    def jacobian(self, q):
        p, jac = real(self, q)
        calls["n"] += 1
        if calls["n"] > 100:  # after start-up (the inverse kinematics of the start pose uses it too)
            jac[6] = 0.0
        return p, jac

    monkeypatch.setattr(ArmModel, "jacobian", jacobian)
    m = simulate(SIM, "line", "E", 400, duration=0.5).metrics
    assert m["fault"] is not None and "non-finite command" in m["fault"]


def test_a_master_woken_long_after_a_slot_skips_the_passed_slots():
    """Live, a stalled master goes on with the latest slot instead of sending the passed ones in a
    burst; within master.max_catch_up it catches up one slot per wake-up. The simulator is never late."""
    nodes = build_nodes(SIM, "line", "E", 400, duration=2.0)
    media = [Medium("arm", SIM.arm_bus.bitrate), Medium("sensor", SIM.sensor_bus.bitrate)]
    Simulation(nodes.all, media, t_start=-STARTUP, t_end=3.0).run(until=0.5)
    master, codec = nodes.master, ArmCodec(SIM.joints.node_ids)
    assert master.skipped_slots == 0 and not master.log.events
    due = master._next_slot
    out = master.on_timer(due + 0.0601)  # woken 60.1 ms after the slot's time
    assert [codec.decode(f)[0] for f in out if f.arbitration_id != 0x77F] == ["command"]
    assert master.skipped_slots == 24
    assert master.log.choices[-1].t == pytest.approx(due + 24 / 400)
    assert master.log.events[-1][1] == "skipped 24 slot(s): woke 60.1 ms after the slot's time"
    due = master._next_slot
    master.on_timer(due + 0.003)  # 3 ms late: caught up
    assert master.skipped_slots == 24 and master._next_slot == pytest.approx(due + 1 / 400)
    master.stop(due + 0.01, None)
    assert master.skipped_slots == 24  # what master.json reports at the end


def test_a_master_stalled_over_its_first_slots_still_starts_its_task_at_0():
    """A master in its run phase before t = 0 that is woken 20 ms after it (a loaded machine) skips
    the first slots as in any stall; its task started at 0, so `hil up` does not call it late."""
    from hil.live.supervisor import late_start

    nodes = build_nodes(SIM, "line", "E", 400, duration=0.5)
    media = [Medium("arm", SIM.arm_bus.bitrate), Medium("sensor", SIM.sensor_bus.bitrate)]
    Simulation(nodes.all, media, t_start=-STARTUP, t_end=3.0).run(until=-0.001)
    master = nodes.master
    assert master.phase == "run" and master._next_slot == 0.0 and not master.log.choices
    master.on_timer(0.0201)
    assert master.skipped_slots == 8 and master.t0 == 0.0
    first = master.log.choices[0].t
    assert first == pytest.approx(0.02)
    assert late_start({"task_start": master.t0, "first_slot": first, "fault": None}, rate=400) == ""


def test_an_arm_enabled_after_task_time_0_starts_the_task_at_its_beginning():
    """A master that sees the arm enabled only after t = 0 (started by hand against a real arm, or
    slow drives) starts the task there, at its beginning, instead of jumping into its middle."""
    def first_choices(t_start):
        nodes = build_nodes(SIM, "line", "E", 400, duration=0.5)
        media = [Medium("arm", SIM.arm_bus.bitrate), Medium("sensor", SIM.sensor_bus.bitrate)]
        Simulation(nodes.all, media, t_start=t_start, t_end=3.0, done=lambda: nodes.master.finished).run()
        return nodes.master

    on_time, late = first_choices(-STARTUP), first_choices(0.3)
    assert on_time.t0 == 0.0 and late.t0 > 0.3 and late.fault is None
    assert late.log.choices[0].t == late.t0
    assert any("the task starts at t = " in text for _, text in late.log.events)
    # the same task from the same pose: the same first decisions, the same task errors
    assert [c.joint for c in late.log.choices[:50]] == [c.joint for c in on_time.log.choices[:50]]
    assert [c.task_error for c in late.log.choices[:50]] == pytest.approx([c.task_error for c in on_time.log.choices[:50]],
                                                                           abs=1e-9)
    assert late.log.summary(late.n, 0.5, late.t0).scheduled == on_time.log.summary(on_time.n, 0.5).scheduled == 200
