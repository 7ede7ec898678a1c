"""Calibration while the robot works: a long run keeps improving the model in use.

The default plant's readings along the first 40 s of the `calibration` tour, every 2 ms,
through the node's session with its default settings. Once the held-out error is down to
the encoders' quantization it no longer tells a good estimate from a better one, so later
estimates are adopted when they are no worse there and their stds are at least
``apply_min_improvement`` smaller: the adopted estimates get better as the samples grow.
"""
import numpy as np
import pytest

from crosshead_calibration import settings as cfg
from crosshead_calibration.sampling import encoder_samples
from crosshead_calibration.scoring import report_section
from crosshead_calibration.session import CalibrationSession, InlineRunner
from crosshead_model.plant import load_plant
from crosshead_planner.scenarios import plan_scenario

TS = 0.002
SECONDS = 40.0


@pytest.fixture(scope="module")
def outcomes():
    plant = load_plant()
    trajectory = plan_scenario("calibration", period=TS, start_time=0.2).trajectory
    poses = np.asarray(trajectory.sample_many(np.arange(int(round(SECONDS / TS)) + 1) * TS)[0])
    values = {**cfg.defaults(), "final_time": SECONDS, "apply": False}
    session = CalibrationSession(values, plant.nominal, runner=InlineRunner())
    solved = []
    for k, angles in enumerate(encoder_samples(plant, poses)):
        solved += session.joint_state(int(round(k * TS * 1e9)), angles).solved
    solved += session.close().solved
    return plant, [o for o in solved if o is not None], session


def test_a_long_run_adopts_better_estimates_as_the_samples_grow(outcomes):
    plant, solved, session = outcomes
    adopted = [o for o in solved if o.adopted]
    quality = [report_section(o.result.parameters, plant, converged=True)["accuracy_ratio"] for o in adopted]
    print("\nadopted at", [round(o.batch.close_ns * 1e-9, 1) for o in adopted], "std [um]",
          [round(o.spread * 1e6, 2) for o in adopted], "N", [round(n, 2) for n in quality])
    assert len(adopted) >= 3 and session.counters["adopted"] == len(adopted)
    first = adopted[0]
    assert first.holdout[0] < 0.95 * first.holdout[1]           # the start model: far off
    for before, after in zip(adopted, adopted[1:]):
        assert after.spread < 0.95 * before.spread
        assert after.holdout[0] <= after.holdout[1]
    assert quality[-1] < quality[0]

