import math

import numpy as np
import pytest

from firmware_emu.world import Surface
from hil.results.metrics import is_stable, rmsd
from master.tasks import Task


def test_eq16_steps_at_the_papers_times():
    s = Surface(height=0.05, step=0.001, omega=5.0)
    steps = s.step_times(3.5)
    assert [round(t, 3) for t in steps if 3.0 < t < 3.5] == [3.037, 3.246]  # Figs. 5-6
    # sin(5t) falls through 0.5 at 3.037 s and through -0.5 at 3.246 s: two 1 mm steps down
    assert s.z(3.03) == pytest.approx(0.051) and s.z(3.05) == pytest.approx(0.05)
    assert s.z(3.25) == pytest.approx(0.049)
    assert Surface(step=0.0).z(1.0) == 0.05 and Surface(step=0.0).step_times(5) == []


def test_bump_profile_and_contact_force():
    s = Surface(height=0.05, step=0.009, stiffness=1730.0, profile="bump", bump_start=1.0, bump_end=2.0)
    assert s.z(0.99) == 0.05 and s.z(1.0) == pytest.approx(0.059) and s.z(2.0) == 0.05
    assert s.step_times(5.0) == [1.0, 2.0]
    assert s.force(0.5, 0.05 - 5 / 1730) == pytest.approx(5.0)  # 2.9 mm into the surface: 5 N
    assert s.force(1.5, 0.05 - 5 / 1730) == pytest.approx(5.0 + 0.009 * 1730)  # on the fork
    assert s.force(0.5, 0.06) == 0.0  # no contact, no pull


def test_stability_is_judged_on_the_settled_rmsd_when_the_scenario_has_a_settle_time():
    task = Task("force", start=(0,) * 7, force_target=5.0)
    t = np.arange(0, 5, 0.001)
    force = np.where(t < 2.5, 15.0, 5.01)  # a large transient, then settled
    rec = {"t": t, "err": np.zeros((len(t), 7)), "force": force}
    whole = rmsd(task, rec)
    settled = rmsd(task, rec, settle=3.0)
    assert whole["rmsd"] == settled["rmsd"] == pytest.approx(math.sqrt(0.5 * 100 + 0.5 * 1e-4), rel=1e-3)
    assert settled["rmsd_settled"] == pytest.approx(0.01)
    assert not is_stable(whole, 0.5, None) and is_stable(settled, 0.5, None)
    assert not is_stable(settled, 0.5, "heartbeat lost from joint(s) 3")


@pytest.mark.parametrize("surface", [Surface(), Surface(profile="bump", step=0.009, bump_start=1.0, bump_end=2.0),
                                     Surface(step=0.0)])
def test_vectorised_surface_equals_the_scalar_one(surface):
    t = np.linspace(-0.5, 7.0, 3001)
    z = 0.0495 + 0.002 * np.sin(3 * t)
    np.testing.assert_array_equal(surface.force_many(t, z), [surface.force(a, b) for a, b in zip(t, z)])


@pytest.mark.parametrize("osc", [0.0, 0.005])
def test_vectorised_reference_equals_the_scalar_one(osc):
    task = Task("osc", start=(0.5, -0.1, 0.3, 0.0, 0.0, 0.05, 0.2), osc_amplitude=osc)
    t = np.linspace(-0.5, 6.0, 777)
    np.testing.assert_allclose(task.reference_many(t), [task.reference(x)[0] for x in t], rtol=0, atol=1e-15)
