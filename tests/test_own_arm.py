"""The user's own arm: third-party URDFs (example-robot-data), any number of joints, task spaces, hil init."""

import json
import os
import subprocess
import sys
from importlib.metadata import distribution
from pathlib import Path

import cantools
import numpy as np
import pytest
from click.testing import CliRunner

from dbc.generate import arm_dbc
from hil.arm.kinematics import ArmModel, KinematicsError, default_tool_frame, read_urdf, wrap_angle
from hil.cli import main
from hil.config import scenario
from hil.config.assemble import check_scenario
from hil.config.scenario import ScenarioError
from hil.sim.run import simulate
from master.control import ControlLaw, Gains
from master.tasks import Task

ROBOTS = Path(distribution("example-robot-data").locate_file("cmeel.prefix/share/example-robot-data/robots"))
PANDA = ROBOTS / "panda_description/urdf/panda.urdf"
UR5 = ROBOTS / "ur_description/urdf/ur5_robot.urdf"
KINOVA = ROBOTS / "kinova_description/robots/kinova.urdf"  # continuous joints
PENDULUM = ROBOTS / "double_pendulum_description/urdf/double_pendulum.urdf"  # joint limits lower = upper = 0
STABLE_RATE = 500  # msg/s: B and E are stable on every task of both arms from here (docs/own-arm.md)


def fd_jacobian(arm, q, h=1e-6):
    jac = np.empty((arm.m, arm.n))
    for i in range(arm.n):
        dq = np.zeros(arm.n)
        dq[i] = h
        d = arm.task(q + dq) - arm.task(q - dq)
        d[arm.angles] = wrap_angle(d[arm.angles])
        jac[:, i] = d / (2 * h)
    return jac


def chain_urdf(kinds, name="chain") -> str:
    """A URDF of a serial chain with one joint per kind (revolute, continuous, prismatic), axes
    alternating z, y, x, 0.1 m links, a tool frame at the end, and a 2-finger gripper."""
    links = [f'<link name="l{i}"/>' for i in range(len(kinds) + 1)]
    joints = []
    for i, kind in enumerate(kinds):
        axis = ("0 0 1", "0 1 0", "1 0 0")[i % 3]
        limit = "" if kind == "continuous" else (
            '<limit lower="-0.3" upper="0.3" effort="1" velocity="1"/>' if kind == "prismatic"
            else '<limit lower="-2.5" upper="2.5" effort="1" velocity="2"/>')
        joints.append(f'<joint name="j{i + 1}" type="{kind}"><parent link="l{i}"/><child link="l{i + 1}"/>'
                      f'<origin xyz="0 0.02 0.1" rpy="0.1 0 0"/><axis xyz="{axis}"/>{limit}</joint>')
    last = f"l{len(kinds)}"
    tool = (f'<link name="tool"/><joint name="tool_joint" type="fixed"><parent link="{last}"/><child link="tool"/>'
            '<origin xyz="0 0 0.05"/></joint>')
    fingers = "".join(
        f'<link name="finger{k}"/><joint name="finger{k}_joint" type="prismatic"><parent link="{last}"/>'
        f'<child link="finger{k}"/><axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="1" velocity="0.1"/></joint>'
        for k in (1, 2))
    return f'<robot name="{name}">{"".join(links)}{"".join(joints)}{tool}{fingers}</robot>'


# -- kinematics of arms this project did not write ---------------------------------------------

@pytest.mark.parametrize("urdf, n, tool", [(PANDA, 7, "panda_hand_tcp"), (UR5, 6, "tool0"),
                                           (KINOVA, 6, "j2s6s200_end_effector")])
def test_third_party_arms_load_their_chain_and_jacobians_match_finite_differences(urdf, n, tool):
    assert default_tool_frame(read_urdf(urdf)) == tool
    for space in ("pose", "position", "joint"):
        arm = ArmModel(urdf, tool_frame=tool, space=space)
        assert arm.n == n and arm.m == {"pose": 6, "position": 3, "joint": n}[space]
        rng = np.random.default_rng(1)
        for _ in range(5):
            q = rng.uniform(np.maximum(arm.lower, -2), np.minimum(arm.upper, 2))
            p, jac = arm.jacobian(q)
            np.testing.assert_allclose(p, arm.task(q), atol=1e-12)
            assert np.max(np.abs(jac - fd_jacobian(arm, q))) <= 1e-6
        qs = rng.uniform(-1, 1, (30, n))
        diff = arm.task_many(qs) - np.array([arm.task(q) for q in qs])
        diff[:, arm.angles] = wrap_angle(diff[:, arm.angles])
        assert np.max(np.abs(diff)) <= 1e-12


@pytest.mark.parametrize("urdf, tool", [(PANDA, "panda_hand_tcp"), (UR5, "tool0"), (KINOVA, "j2s6s200_end_effector"),
                                        (None, "tool")])
def test_the_batched_truth_is_the_same_with_the_constant_products_merged(urdf, tool, tmp_path):
    """The truth samples multiply each stack of rotations by a constant matrix as one product of all
    rows (hil.arm.kinematics._times_constant) where that gives the N small products' numbers to the
    bit, as a probe at first use found: here it must, on arms of every joint type."""
    from hil.arm import kinematics

    if urdf is None:
        urdf = tmp_path / "mixed.urdf"
        urdf.write_text(chain_urdf(["revolute", "prismatic", "continuous", "revolute", "prismatic", "revolute"]))
    assert kinematics._stack_merges_exactly()
    arm = ArmModel(urdf, tool_frame=tool, space="pose")
    qs = np.random.default_rng(4).uniform(-2.5, 2.5, (3000, arm.n))
    merged = arm.task_many_reference(qs)
    kinematics._MERGES[0] = False
    try:
        stacked = arm.task_many_reference(qs)
    finally:
        kinematics._MERGES[0] = True
    assert np.array_equal(merged, stacked)


@pytest.mark.parametrize("urdf, tool, space", [(PANDA, "panda_hand_tcp", "pose"), (UR5, "tool0", "pose"),
                                               (KINOVA, "j2s6s200_end_effector", "position"), (None, "tool", "pose")])
def test_the_compiled_truth_is_the_numpy_truth_and_pinocchios(urdf, tool, space, tmp_path):
    """task_many compiled (hil/arm/_cchain.c, what the truth samples use) against the numpy batch
    (task_many_reference) and against Pinocchio per configuration: to 1e-12 (the placements are
    rounded by different operations: Pinocchio's joint transforms, numpy's Rodrigues and BLAS)."""
    if urdf is None:
        urdf = tmp_path / "mixed.urdf"
        urdf.write_text(chain_urdf(["revolute", "prismatic", "continuous", "revolute", "prismatic", "revolute"]))
    arm = ArmModel(urdf, tool_frame=tool, space=space)
    assert arm._compiled is not None
    qs = np.random.default_rng(5).uniform(-2.5, 2.5, (2000, arm.n))
    compiled = arm.task_many(qs[:, ::-1][:, ::-1])  # (a view that is not C-contiguous)
    for other in (arm.task_many_reference(qs), np.array([arm.task(q) for q in qs[:300]])):
        diff = compiled[:len(other)] - other
        diff[:, 3:] = wrap_angle(diff[:, 3:])
        assert np.max(np.abs(diff)) <= 1e-12
    assert arm.task_many(np.empty((0, arm.n))).shape == (0, arm.m)


def test_panda_fingers_are_left_out_and_limits_come_from_the_urdf():
    arm = ArmModel(PANDA, tool_frame="panda_hand_tcp", space="pose")
    assert arm.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert arm.lower[3] == pytest.approx(-3.0718) and arm.upper[3] == pytest.approx(-0.0698)
    kinova = ArmModel(KINOVA, tool_frame="j2s6s200_end_effector", space="pose")
    assert np.isinf(kinova.lower[0]) and np.isinf(kinova.upper[0])  # continuous: no limits


def test_prismatic_and_continuous_joints_and_locked_joints(tmp_path):
    path = tmp_path / "mixed.urdf"
    path.write_text(chain_urdf(["revolute", "prismatic", "continuous", "revolute", "prismatic", "revolute"]))
    arm = ArmModel(path, space="pose")
    assert arm.n == 6 and list(arm.prismatic) == [False, True, False, False, True, False]
    q = np.array([0.3, 0.1, -0.7, 0.4, -0.05, 0.2])
    assert np.max(np.abs(arm.jacobian(q)[1] - fd_jacobian(arm, q))) <= 1e-6
    np.testing.assert_allclose(arm.task_many(q[None])[0], arm.task(q), atol=1e-12)
    # a prismatic joint moves the tool along its axis by exactly its value
    q2 = q.copy()
    q2[1] += 0.01
    assert np.linalg.norm(arm.tool_position(q2) - arm.tool_position(q)) == pytest.approx(0.01, abs=1e-12)
    locked = ArmModel(path, space="position", locked=(("j2", 0.1),))
    assert locked.n == 5 and "j2" not in locked.joint_names
    np.testing.assert_allclose(locked.tool_position(np.delete(q, 1)), arm.tool_position(q), atol=1e-12)
    named = ArmModel(path, space="position", joints=("j1", "j3", "j4"))
    assert named.joint_names == ["j1", "j3", "j4"]


@pytest.mark.parametrize("kwargs, key, text", [
    (dict(joints=("j3", "j1")), "arm.joints", "from the base to the tool"),
    (dict(joints=("finger1_joint",)), "arm.joints", "not on the chain"),
    (dict(joints=("nosuch",)), "arm.joints", "no joint named"),
    (dict(locked=(("nosuch", 0.0),)), "arm.locked.nosuch", "no joint named"),
    (dict(locked=(("j1", 3.0),)), "arm.locked.j1", "outside the joint's limits"),
    (dict(tool_frame="gripper"), "arm.tool_frame", "no frame named 'gripper'"),
    (dict(space="pose+elbow"), "task.space", "needs at least 7 joints"),
    (dict(space="cartesian"), "task.space", "unknown task space"),
])
def test_arm_errors_name_their_key(tmp_path, kwargs, key, text):
    path = tmp_path / "a.urdf"
    path.write_text(chain_urdf(["revolute"] * 4))
    with pytest.raises(KinematicsError, match=text) as err:
        ArmModel(path, **{"space": "pose", **kwargs})
    assert err.value.key == key


def test_one_to_thirty_two_joints(tmp_path):
    for n in (1, 32):
        path = tmp_path / f"c{n}.urdf"
        path.write_text(chain_urdf(["revolute"] * n))
        assert ArmModel(path, space="joint").n == n
    path = tmp_path / "c33.urdf"
    path.write_text(chain_urdf(["revolute"] * 33))
    with pytest.raises(KinematicsError, match="at most 32"):
        ArmModel(path, space="joint")


# -- the control law where J is not square -----------------------------------------------------

def test_redundant_arm_tracks_the_task_and_pulls_its_null_space_to_the_start_pose():
    arm = ArmModel(PANDA, tool_frame="panda_hand_tcp", space="pose")
    q_rest = np.array([-0.72, -0.84, -0.27, -2.34, -0.39, 1.41, -1.38])
    task = Task("line", start=tuple(arm.task(q_rest)), space="pose")
    law = ControlLaw(arm, task, Gains(a=5.0, damping=1e-4, null_gain=1.0), np.full(7, 10.0), q_rest=q_rest)
    q = q_rest + 0.05 * np.random.default_rng(0).standard_normal(7)
    u, jac = law(1.0, q)
    p_d, dp_d = task.reference(1.0)
    err = p_d - arm.task(q)
    err[arm.angles] = wrap_angle(err[arm.angles])
    np.testing.assert_allclose(jac @ u, 5.0 * err + dp_d, atol=1e-6)  # the task velocity is met
    null = u - np.linalg.pinv(jac) @ (jac @ u)  # the part of u that leaves p unchanged
    np.testing.assert_allclose(null, (np.eye(7) - np.linalg.pinv(jac) @ jac) @ (q_rest - q), atol=1e-6)


# -- hil init on arms this project did not write, then hil sim and hil up ------------------------

@pytest.fixture(scope="module")
def own_arms(tmp_path_factory):
    out = tmp_path_factory.mktemp("arms")
    for name, urdf in (("panda", PANDA), ("ur5", UR5)):
        result = CliRunner().invoke(main, ["init", "--urdf", str(urdf), "--out", str(out / f"{name}.toml")])
        assert result.exit_code == 0, result.output
        assert "manipulability" in result.output and "condition number of J" in result.output
    return out


@pytest.mark.parametrize("name, n", [("panda", 7), ("ur5", 6)])
def test_init_writes_a_scenario_and_a_dbc_for_n_joints(own_arms, name, n):
    s = scenario.load(own_arms / f"{name}.toml")
    check_scenario(s)
    assert s.joints.node_ids == list(range(1, n + 1)) and s.task.space == "pose" and len(s.task.start) == 6
    db = cantools.database.load_file(own_arms / f"{name}.dbc")  # RPDO1, TPDO1, EMCY, HB per joint
    assert len(db.messages) == 4 * n + 3 and db.get_message_by_name(f"RPDO1_J{n}").frame_id == 0x200 + n


@pytest.mark.parametrize("name", ["panda", "ur5"])
@pytest.mark.parametrize("task", ["line", "osc", "force"])
@pytest.mark.parametrize("scheme", ["B", "E"])
def test_own_arm_is_stable_in_simulation(own_arms, name, task, scheme):
    s = scenario.load(own_arms / f"{name}.toml")
    m = simulate(s, task, scheme, STABLE_RATE, duration=5.0).metrics
    assert m["fault"] is None and m["stable"], m


def test_init_refuses_bad_input_with_one_line(tmp_path, own_arms):
    runner = CliRunner()
    cases = [
        (["--urdf", str(PANDA), "--out", str(own_arms / "panda.toml")], "exists (give --force"),
        (["--urdf", str(tmp_path / "none.urdf"), "--out", str(tmp_path / "x.toml")], "no file"),
        (["--urdf", str(PANDA), "--out", str(tmp_path / "x.txt")], "ends in .toml"),
        (["--urdf", str(PANDA), "--out", str(tmp_path / "x.toml"), "--lock", "panda_joint1"], "JOINT=VALUE"),
        (["--urdf", str(PANDA), "--out", str(tmp_path / "x.toml"), "--tool", "nosuch"], "no frame named 'nosuch'"),
        (["--urdf", str(PANDA), "--out", str(tmp_path / "x.toml"), "--lock", "panda_joint4=1"], "outside the joint"),
        (["--urdf", str(PENDULUM), "--out", str(tmp_path / "x.toml")], f"{PENDULUM}: a joint's range is too small"),
    ]
    for args, text in cases:
        result = runner.invoke(main, ["init", *args])
        assert result.exit_code == 2 and text in result.output, (args, result.output)
        assert "Traceback" not in result.output
    assert not (tmp_path / "x.toml").exists()


def test_small_arms_get_a_smaller_task_space(tmp_path):
    for kinds, space in ((["revolute"], "joint"), (["revolute", "prismatic", "revolute", "revolute"], "position")):
        urdf = tmp_path / f"a{len(kinds)}.urdf"
        urdf.write_text(chain_urdf(kinds))
        out = tmp_path / f"a{len(kinds)}.toml"
        result = CliRunner().invoke(main, ["init", "--urdf", str(urdf), "--out", str(out)])
        assert result.exit_code == 0, result.output
        s = scenario.load(out)
        assert s.task.space == space
        m = simulate(s, "line", "E", 300, duration=2.0).metrics
        assert m["fault"] is None and m["stable"], m
        missing = "force" if space == "joint" else "osc"
        with pytest.raises(ScenarioError, match="task.space: the .* task"):
            simulate(s, missing, "E", 300, duration=1.0)


def test_scenario_checks_that_need_the_arm(tmp_path, own_arms):
    text = (own_arms / "ur5.toml").read_text()

    def check(old, new):
        path = tmp_path / "ur5.toml"
        path.write_text(text.replace(old, new, 1))
        (tmp_path / "ur5.dbc").write_text((own_arms / "ur5.dbc").read_text())
        with pytest.raises(ScenarioError) as err:
            check_scenario(scenario.load(path))
        return str(err.value)

    assert "joints.node_ids: needs one node id per actuated joint: 6" in check("node_ids = [1, 2, 3, 4, 5, 6]",
                                                                                "node_ids = [1, 2, 3, 4, 5]")
    assert "arm.q_seed: needs 6 values" in check("q_seed = [", "q_seed = [0.0, ")
    assert "task.start: needs 6 task coordinates" in check("start = [", "start = [0.0, ")
    assert "joints.max_velocity: 100 is more than the DBC's command signal" in check("max_velocity = 3.15",
                                                                                      "max_velocity = 100")
    assert "outside the joints' position limits: elbow_joint" in check(
        "[joints]", "[joints]\nposition_limits = [[-6, 6], [-6, 6], [-0.1, 0.1], [-6, 6], [-6, 6], [-6, 6]]")
    assert "arm.tool_frame: " in check('tool_frame = "tool0"', 'tool_frame = "nosuch"')
    assert "arm.urdf: no file" in check("urdf = ", 'urdf = "nosuch.urdf"\n# ')


def test_show_checks_what_a_run_checks(tmp_path, own_arms):
    text = (own_arms / "ur5.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("urdf = ", 'urdf = "missing.urdf"\n# ', 1))
    result = CliRunner().invoke(main, ["show", "--scenario", str(path)])
    assert result.exit_code == 2 and "arm.urdf: no file 'missing.urdf'" in result.output
    assert result.output.count("\n") == 1


def test_shipped_dbc_is_what_the_generator_makes():
    assert (Path(__file__).parents[1] / "dbc" / "arm.dbc").read_text() == arm_dbc()


@pytest.mark.parametrize("name, n", [("panda", 7), ("ur5", 6)])
def test_up_runs_an_own_arm_with_one_process_per_joint(own_arms, tmp_path, bus_dir, name, n):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--scenario", str(own_arms / f"{name}.toml"),
                           "--task", "line", "--scheme", "E", "--rate", "500", "--duration", "5", "--out", str(out),
                           "--priority", "none", "--startup", "3"],
                          capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    logs = sorted(p.name for p in (out / "logs").glob("joint*.log"))
    assert logs == [f"joint{i}.log" for i in range(1, n + 1)]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fault"] is None and len(metrics["commands_per_joint"]) == n
    assert all(c > 0 for c in metrics["commands_per_joint"])


def _tight_limits(s, margin=0.005):
    """joints.position_limits of q_start +- margin: the line task drives some joint into one."""
    from hil.config.assemble import arm_model, start_configuration

    q0 = start_configuration(s, arm_model(s))
    return "[" + ", ".join(f"[{float(q) - margin!r}, {float(q) + margin!r}]" for q in q0) + "]"


def test_a_joint_driven_into_its_limit_stops_faults_and_is_reported_in_simulation():
    from hil.sim.sweep import apply_overrides

    s = scenario.load("paper-sim")
    limits = scenario.tomllib.loads(f"v = {_tight_limits(s)}")["v"]
    m = simulate(apply_overrides(s, [("joints", "position_limits", limits)]), "line", "E", 300).metrics
    assert m["fault"] is not None and "position limit (EMCY 0x8612)" in m["fault"], m["fault"]
    assert not m["stable"] and m["emcy"] >= 1


def test_a_joint_driven_into_its_limit_stops_the_live_run(tmp_path, bus_dir):
    s = scenario.load("paper-robot")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--task", "line", "--scheme", "E", "--rate", "300",
                           "--duration", "3", "--out", str(out), "--priority", "none", "--startup", "3",
                           "--set", f"joints.position_limits={_tight_limits(s)}"],
                          capture_output=True, text=True, timeout=240, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 1, proc.stdout + proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert "position limit (EMCY 0x8612)" in metrics["fault"], metrics["fault"]
    assert "Traceback" not in proc.stdout + proc.stderr
