import csv

import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.sim.sweep import min_stable_rate, thresholds, write_results, write_thresholds


def rows(stable_by_rate, task="force", scheme="E"):
    return [{"task": task, "scheme": scheme, "rate": r, "rmsd": 1.0, "unit": "N", "stable": s, "bus_load": 0.1}
            for r, s in stable_by_rate.items()]


@pytest.mark.parametrize("pattern, expected", [
    ({50: False, 100: True, 200: True}, 100),
    ({50: True, 100: True, 200: True}, 50),
    ({50: True, 100: False, 200: True}, 200),  # must stay stable at every higher rate
    ({50: False, 100: True, 200: False}, None),  # not stable at the highest rate: never
    ({200: True, 50: False, 100: True}, 100),  # order of the rows does not matter
])
def test_threshold_rule(pattern, expected):
    assert min_stable_rate(rows(pattern)) == expected


def test_csv_format(tmp_path):
    data = rows({50.0: False, 130.0: True}) + rows({50.0: True, 130.0: True}, scheme="B")
    write_results(data, tmp_path / "results.csv")
    write_thresholds(thresholds(data) + [{"task": "force", "scheme": "C", "min_stable_rate": None}],
                     tmp_path / "thresholds.csv")
    lines = (tmp_path / "results.csv").read_text().splitlines()
    assert lines[0] == "task,scheme,rate,rmsd,unit,stable,bus_load"
    assert lines[1] == "force,E,50,1,N,false,0.1"
    assert lines[2] == "force,E,130,1,N,true,0.1"
    assert (tmp_path / "thresholds.csv").read_text().splitlines() == [
        "task,scheme,min_stable_rate", "force,E,130", "force,B,50", "force,C,"]


def test_small_sweep_end_to_end(tmp_path):
    args = ["sweep", "--task", "force", "--schemes", "B,E", "--rates", "100,400", "--duration", "0.4",
            "--jobs", "2"]
    for out in ("a", "b"):
        result = CliRunner().invoke(main, args + ["--out", str(tmp_path / out)])
        assert result.exit_code == 0, result.output
    with open(tmp_path / "a" / "results.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [(r["scheme"], r["rate"]) for r in table] == [("B", "100"), ("B", "400"), ("E", "100"), ("E", "400")]
    assert all(r["stable"] in ("true", "false") and r["unit"] == "N" for r in table)
    assert 0 < float(table[0]["bus_load"]) < 1
    with open(tmp_path / "a" / "thresholds.csv") as fh:
        assert [r["scheme"] for r in csv.DictReader(fh)] == ["B", "E"]
    for name in ("results.csv", "thresholds.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_sweep_refuses_a_rate_the_bus_cannot_carry(tmp_path):
    result = CliRunner().invoke(main, ["sweep", "--rates", "100,9000", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "more than the arm bus carries" in result.output
    assert not (tmp_path / "results.csv").exists()


def test_paper_on_a_tiny_grid_writes_every_output(tmp_path):
    result = CliRunner().invoke(main, ["paper", "--rates", "130,450", "--duration", "0.4", "--jobs", "2",
                                       "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    for name in ("results.csv", "thresholds.csv", "summary.json", "fig2_line.png", "fig3_osc.png",
                 "fig4_force.png", "fig5_force_130.png", "fig6_force_450.png", "fig7_joint_rates.png",
                 "fig5_force_130.csv", "fig7_joint_rates.csv"):
        assert (tmp_path / name).stat().st_size > 0, name
        if name.endswith(".png"):
            assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 1 + 3 * 5 * 2
    # one process: the runs and the figures (drawn one after the other) byte for byte the same
    serial = tmp_path / "serial"
    result = CliRunner().invoke(main, ["paper", "--rates", "130,450", "--duration", "0.4", "--jobs", "1",
                                       "--out", str(serial)])
    assert result.exit_code == 0, result.output
    for path in sorted(serial.iterdir()):
        assert path.read_bytes() == (tmp_path / path.name).read_bytes(), path.name


def test_paper_with_seeds_has_intervals_and_error_bars(tmp_path):
    from click.testing import CliRunner

    from hil.cli import main
    from hil.config import scenario

    noisy = tmp_path / "noisy.toml"
    noisy.write_text(scenario.resolve("paper-sim").read_text().replace("noise = 0.0", "noise = 0.5", 1)
                     .replace('urdf = "paper_arm7.urdf"', f'urdf = "{scenario.MODEL_DIR / "paper_arm7.urdf"}"'))
    out = tmp_path / "paper"
    result = CliRunner().invoke(main, ["paper", "--scenario", str(noisy), "--rates", "450", "--duration", "0.3",
                                       "--seeds", "2", "--jobs", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3 * 5 * 2 and {r["seed"] for r in rows} == {"0", "1"}
    with open(out / "summary.csv") as fh:
        points = list(csv.DictReader(fh))
    force_e = next(p for p in points if p["task"] == "force" and p["scheme"] == "E")
    assert float(force_e["rmsd_ci95_low"]) < float(force_e["rmsd_mean"]) < float(force_e["rmsd_ci95_high"])
    with open(out / "thresholds.csv") as fh:
        assert "min_stable_rate_low" in fh.readline()
    for name in ("fig2_line.png", "fig4_force.png", "fig5_force_130.png", "summary.json"):
        assert (out / name).stat().st_size > 0


def test_a_sweep_loads_its_scenario_once_and_again_when_the_file_changes(tmp_path):
    from hil.config.scenario import SCENARIO_DIR
    from hil.sim.sweep import RunSpec, _scenario

    path = tmp_path / "mine.toml"
    text = (SCENARIO_DIR / "paper-sim.toml").read_text()
    path.write_text(text)
    spec = RunSpec(str(path), "line", "E", 450.0)
    first = _scenario(spec)
    assert _scenario(spec) == first and _scenario(spec) is not first and first.task.duration == 5.0
    path.write_text(text.replace("duration = 5.0 ", "duration = 2.5 "))
    assert _scenario(spec).task.duration == 2.5
    over = RunSpec(str(path), "line", "E", 450.0, overrides=(("task", "duration", 1.0),))
    assert _scenario(over).task.duration == 1.0 and _scenario(spec).task.duration == 2.5


def test_overrides_equal_in_value_but_not_in_type_are_not_taken_for_each_other():
    from hil.config.scenario import ScenarioError
    from hil.sim.sweep import RunSpec, _scenario

    assert _scenario(RunSpec("paper-robot", "line", "E", 450.0, overrides=(("master", "kp", 1),))).master.kp == 1
    with pytest.raises(ScenarioError, match="number"):
        _scenario(RunSpec("paper-robot", "line", "E", 450.0, overrides=(("master", "kp", True),)))
    negative = _scenario(RunSpec("paper-robot", "line", "E", 450.0, overrides=(("master", "kp", -0.0),)))
    assert str(negative.master.kp) == "-0.0"


def test_the_early_drawer_draws_in_order_hands_back_what_it_did_not_begin_and_raises_what_failed():
    import threading
    import time

    from hil.results.drawing import EarlyDrawer

    drawn, begun, release = [], threading.Event(), threading.Event()

    def slow(name):
        begun.set()
        release.wait(10)
        drawn.append(name)

    drawer = EarlyDrawer()
    drawer.start()
    drawer.put((drawn.append, ("first",), {}))
    drawer.put((slow, ("second",), {}))
    assert begun.wait(10)  # the second is being drawn: the third waits behind it
    drawer.put((drawn.append, ("third",), {}))
    drawer.put((drawn.append, ("fourth",), {}))
    done = {}
    finisher = threading.Thread(target=lambda: done.setdefault("left", drawer.finish()))
    finisher.start()  # finish lets the second end and begins nothing more
    for _ in range(10_000):
        if drawer._finishing:
            break
        time.sleep(0.001)
    release.set()
    finisher.join(10)
    left = done["left"]
    assert drawn == ["first", "second"] and [p[1] for p in left] == [("third",), ("fourth",)]

    never = EarlyDrawer()  # never started (no run came in): everything is left
    never.put((drawn.append, ("x",), {}))
    assert [p[1] for p in never.finish()] == [("x",)]

    tried = threading.Event()

    def broken():
        tried.set()
        raise ValueError("no such axis")

    failing = EarlyDrawer()
    failing.start()
    failing.put((broken, (), {}))
    assert tried.wait(10)
    failing.put((drawn.append, ("after",), {}))
    assert [p[1] for p in failing.finish()] == [("after",)]  # nothing more drawn after a failure
    assert isinstance(failing.error, ValueError) and "after" not in drawn


class _DrawsAll:
    """EarlyDrawer variants for hil.sim.paper: one that draws every figure given to it before it
    finishes, one that never starts (every figure then drawn by draw_all, one after the other)."""

    @staticmethod
    def patched(monkeypatch, mode):
        from hil.results import drawing
        from hil.sim import paper

        class Drawer(drawing.EarlyDrawer):
            made: list = []

            def __init__(self):
                super().__init__()
                self.made.append(self)

            def start(self):
                if mode == "thread":
                    super().start()

            def finish(self):
                if mode == "thread" and self.started:
                    self._queue.put(None)  # (it ends at this one, having drawn what came before)
                    self._thread.join()
                return super().finish()

        monkeypatch.setattr(paper, "EarlyDrawer", Drawer)
        return Drawer


def test_paper_figures_drawn_by_the_thread_are_those_drawn_one_after_the_other(tmp_path, monkeypatch):
    from hil.sim.paper import reproduce

    drawers = {}
    for mode in ("thread", "serial"):
        drawer = _DrawsAll.patched(monkeypatch, mode)
        reproduce("paper-sim", tmp_path / mode, rates=[130, 450], duration=0.3, jobs=1, schemes=["D", "E"])
        (drawers[mode],) = drawer.made
    assert drawers["thread"].drawn == 6 and drawers["serial"].drawn == 0
    names = sorted(p.name for p in (tmp_path / "serial").iterdir())
    assert len([n for n in names if n.endswith(".png")]) == 6
    for name in names:
        assert (tmp_path / "thread" / name).read_bytes() == (tmp_path / "serial" / name).read_bytes(), name


def test_a_figure_that_fails_in_the_thread_leaves_every_number_written_and_is_raised(tmp_path, monkeypatch):
    from hil.results import figures
    from hil.sim.paper import reproduce

    _DrawsAll.patched(monkeypatch, "thread")

    def broken(*args, **kwargs):
        raise RuntimeError("cannot draw the force")

    monkeypatch.setattr(figures, "force_vs_time", broken)
    with pytest.raises(RuntimeError, match="cannot draw the force"):
        reproduce("paper-sim", tmp_path, rates=[130, 450], duration=0.3, jobs=1, schemes=["E"])
    for name in ("results.csv", "thresholds.csv", "summary.json", "fig5_force_130.csv", "fig7_joint_rates.csv",
                 "fig2_line.png", "fig3_osc.png", "fig4_force.png", "fig7_joint_rates.png"):
        assert (tmp_path / name).stat().st_size > 0, name


@pytest.mark.parametrize("jobs", [1, 2])
def test_run_grid_reports_each_row_as_it_comes_and_starts_the_runs_in_the_order_given(jobs):
    from hil.sim.sweep import RunSpec, run_grid

    specs = [RunSpec("paper-sim", task, "E", rate, 0.2) for task in ("line", "force") for rate in (100.0, 400.0)]
    seen = {}
    rows = run_grid(specs, jobs=jobs, on_result=lambda i, row: seen.setdefault(i, row),
                    order=lambda spec: (spec.task != "force", spec.rate))
    assert sorted(seen) == [0, 1, 2, 3] and all(seen[i] is rows[i] for i in seen)
    assert [(r["task"], r["rate"]) for r in rows] == [(s.task, s.rate) for s in specs]
    if jobs == 1:  # one after the other: the order given (force first, lowest rate first)
        assert list(seen) == [2, 3, 0, 1]


def _touch(path):
    path.write_text("drawn")


def _cannot(path):
    raise OSError(f"cannot write {path.name}")


@pytest.mark.parametrize("jobs", [1, 2])
def test_draw_all_draws_every_plot_and_then_raises_the_first_failure(tmp_path, jobs):
    from hil.results.drawing import draw_all

    paths = [tmp_path / f"fig{k}.png" for k in range(4)]
    plots = [(_touch, (paths[0],), {}), (_cannot, (paths[1],), {}), (_cannot, (paths[2],), {}), (_touch, (paths[3],), {})]
    with pytest.raises(OSError, match="cannot write fig1.png"):
        draw_all(plots, jobs)
    assert paths[0].exists() and paths[3].exists()
