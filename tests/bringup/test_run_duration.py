"""A run longer than its scenario repeats the scenario's lap: ``crosshead run --duration``
without ``--laps`` plans the fewest laps whose run fills the duration."""
import dataclasses

from crosshead_bringup.run import laps_for_duration, planned_duration
from crosshead_bringup.suite import SCENARIOS


def _lasts(name, laps):
    settings = SCENARIOS[name]
    return planned_duration(dataclasses.replace(settings, planner={**settings.planner, "laps": laps}))


def test_a_longer_run_gets_the_fewest_laps_that_fill_it():
    laps = laps_for_duration(SCENARIOS["stadium"], 20.0)
    assert laps is not None and laps > 2
    assert _lasts("stadium", laps) >= 20.0 > _lasts("stadium", laps - 1)
    # the legacy calibration runs two laps of its own; 60 s need more
    laps = laps_for_duration(SCENARIOS["calibration_legacy"], 60.0)
    assert _lasts("calibration_legacy", laps) >= 60.0 > _lasts("calibration_legacy", laps - 1)


def test_a_run_its_own_laps_fill_or_a_scenario_without_a_lap_is_left_alone():
    assert laps_for_duration(SCENARIOS["stadium"], 1.0) is None
    assert laps_for_duration(SCENARIOS["stadium"], planned_duration(SCENARIOS["stadium"])) is None
    assert laps_for_duration(SCENARIOS["hold"], 60.0) is None
