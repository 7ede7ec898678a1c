"""The report's figures: drawn from plain arrays (report_figures), by a helper process beside
the rest of the report, or in the report's own process when the helper cannot draw them.

Display thinning keeps the extremes of every run of samples, so no spike disappears from a
long series; the helper and the in-process drawing give the same files.
"""
import hashlib
import subprocess
import sys

import numpy as np
import pytest
from test_report_robustness import messages, store, valid_run, write_bag  # noqa: F401 - fixtures

from crosshead_bringup import report as report_module
from crosshead_bringup.report_figures import MAX_LINE_POINTS, _envelope, draw_figures


def arrays(n: int, calibration: int = 0) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.002
    pose = np.c_[0.1 * np.cos(t), 0.1 * np.sin(t), 0.01 * t]
    return {"t": t, "pose": pose, "reference": pose + 1e-4, "floor": np.full(n, 4e-4),
            "torques": np.c_[np.sin(t), np.cos(t), -np.sin(t), -np.cos(t)], "internal": np.zeros(n),
            "calibration_t": np.linspace(0.0, t[-1], calibration),
            "calibration_std": np.geomspace(1e-3, 1e-5, calibration)}


def test_envelope_keeps_every_sample_of_a_short_series():
    assert np.array_equal(_envelope(np.arange(MAX_LINE_POINTS, dtype=float)), np.arange(MAX_LINE_POINTS))


def test_envelope_of_a_long_series_keeps_its_spikes_in_order_and_its_size_bounded():
    rng = np.random.default_rng(3)
    values = rng.normal(0.0, 1.0, 150_001)
    spikes = [17, 70_000, 150_000]
    values[spikes] = [50.0, -60.0, 70.0]
    keep = _envelope(values)
    assert set(spikes) <= set(keep.tolist())
    assert np.all(np.diff(keep) > 0)
    assert keep.size <= MAX_LINE_POINTS + 2 * (-(-values.size // (MAX_LINE_POINTS // 2)))
    assert values[keep].max() == values.max() and values[keep].min() == values.min()


def test_envelope_shows_a_gap_where_a_run_holds_nan():
    values = np.ones(40_000)
    values[20_000] = np.nan
    assert np.isnan(values[_envelope(values)]).any()


def test_draw_figures_writes_both_pngs_only_with_estimates(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    assert [p.name for p in draw_figures(arrays(2000), tmp_path / "a")] == ["report.png"]
    paths = draw_figures(arrays(60_000, calibration=12), tmp_path / "b")
    assert [p.name for p in paths] == ["report.png", "calibration.png"]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5_000


def test_the_helper_script_draws_what_its_job_file_names(tmp_path):
    import pickle
    job = tmp_path / "job.pickle"
    job.write_bytes(pickle.dumps({"arrays": arrays(500, calibration=3), "out_dir": str(tmp_path)}))
    done = subprocess.run([sys.executable, "-m", "crosshead_bringup.report_figures"], input=f"{job}\n",
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "report.png").is_file() and (tmp_path / "calibration.png").is_file()
    bad = subprocess.run([sys.executable, "-m", "crosshead_bringup.report_figures"],
                         input=f"{tmp_path / 'missing.pickle'}\n", capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "missing.pickle" in bad.stderr


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def bag(messages, tmp_path_factory):  # noqa: F811 - the fixture of test_report_robustness
    return write_bag(tmp_path_factory.mktemp("figures") / "bag", valid_run(messages), messages)


def test_report_figures_by_the_helper_equal_those_drawn_in_process(bag, tmp_path, monkeypatch):
    by_helper = report_module.write_report(bag, tmp_path / "helper")
    names = [p.name for p in by_helper.figures]
    assert names == ["report.png", "calibration.png"]      # the run has calibration estimates
    assert not by_helper.notes

    class Broken(report_module._FigureHelper):
        def __init__(self):
            super().__init__()
            self.process.kill()             # as if it had crashed before it took the job
            self.process.wait()

    monkeypatch.setattr(report_module, "_FigureHelper", Broken)
    in_process = report_module.write_report(bag, tmp_path / "self")
    assert any("figure helper failed" in note for note in in_process.notes)
    assert [p.name for p in in_process.figures] == names
    for name in names:
        assert _digest(tmp_path / "self" / name) == _digest(tmp_path / "helper" / name)
    assert (tmp_path / "self" / "report.json").read_text() == (tmp_path / "helper" / "report.json").read_text()
