"""``crosshead sweep``: cases on Dask equal direct harness runs, do not depend on the worker
count, resume without repeating a finished case, report failing cases, refuse bad arguments."""
import csv
import json
import math
from multiprocessing import resource_tracker

import pytest

from crosshead_bringup import sweep as sw
from crosshead_bringup.cli import main

# multiprocessing's resource tracker (Dask's worker processes are spawned) lives as long as
# this interpreter: started here, before any test, it is not a process a test leaves behind
resource_tracker.ensure_running()

#: Short cases: the sweep machinery is under test, not the controllers.
DURATION = 0.6

DELTA_FAULT_PLANT = """\
mechanism: delta_3prs
seed: 1
faults: [{drive: 1, time: 0.3}]   # slider 1 loses its force: the platform falls
"""


def _metrics_close(a, b, tol=1e-12):
    """The metrics of two records agree to ``tol`` (relative above 1), wall-clock figures aside."""
    assert a.keys() == b.keys()
    for section in a:
        assert a[section].keys() == b[section].keys(), section
        for key, va in a[section].items():
            if key in sw.WALL_CLOCK_KEYS:
                continue
            vb = b[section][key]
            if isinstance(va, float) and math.isnan(va):
                assert math.isnan(vb), (section, key)
                continue
            assert abs(va - vb) <= tol * max(1.0, abs(va)), (section, key, va, vb)


def _direct_metrics(scenario, strategy, seed, duration):
    """The case computed by hand, one harness call, as ``crosshead compare`` does it."""
    from crosshead_bringup.harness import run
    from crosshead_bringup.metrics import metrics
    from crosshead_bringup.suite import SCENARIOS
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.mechanism import get_mechanism
    from crosshead_planner.scenarios import plan_scenario

    settings = SCENARIOS[scenario]
    mech = get_mechanism(settings.mechanism)
    plan = plan_scenario(settings.planner_scenario, period=settings.period, start_time=settings.start_time)
    result = run(mech.load_plant(None, seed=seed), plan.trajectory,
                 ControllerSettings.for_mechanism(mech, strategy=strategy, period=settings.period),
                 duration=duration)
    return json.loads(json.dumps(metrics(result)))


@pytest.fixture
def cluster():
    """A LocalCluster of two single-threaded worker processes, for this test only."""
    with sw.local_cluster(2) as c:
        yield c


def _cases():
    return sw.build_cases(["stadium", "delta_square"], ["idc", "pd_computed_torque"], [1, 2], duration=DURATION)


def test_cli_sweep_equals_direct_harness_runs_and_writes_its_files(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "--scenarios", "stadium", "delta_square", "--strategies", "idc", "gpc",
                 "--seeds", "1-2", "--duration", str(DURATION), "--workers", "2", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    records = [json.loads(p.read_text()) for p in sorted((out / "cases").glob("*.json"))]
    assert len(records) == 8
    for rec in records:
        inputs = rec["inputs"]
        assert rec["status"] == "ok" and rec["error"] == ""
        assert rec["sim_s"] == pytest.approx(DURATION)
        _metrics_close(rec["metrics"], _direct_metrics(inputs["scenario"], inputs["strategy"], inputs["seed"],
                                                       DURATION))
    with (out / "sweep.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and {r["status"] for r in rows} == {"ok"}
    assert {"scenario", "strategy", "seed", "status", "error", "e_xy_over_floor_mm", "tracking.e_xy_max_mm",
            "torque.peak_Nm", "loop.missed_steps", "tracking.e_psi_max_mrad", "tracking.e_z_max_mm"} <= set(rows[0])
    md = (out / "sweep.md").read_text()
    assert "## stadium (crosshead)" in md and "## delta_square (delta_3prs)" in md and "| gpc | 2 / 2 |" in md
    assert (out / "sweep.png").stat().st_size > 10_000
    assert "8 cases: 8 run now, 0 from" in captured.out
    assert "100 %" in captured.err         # the progress, a line per tenth outside a terminal


def test_results_do_not_depend_on_the_worker_count_or_the_cluster(tmp_path, cluster):
    cases = _cases()
    one = sw.sweep(cases, tmp_path / "one", workers=1)
    two = sw.sweep(cases, tmp_path / "two", scheduler=cluster.scheduler_address)
    assert (one.workers, two.workers) == (1, 2)
    assert one.computed == two.computed == len(cases) == 8
    for a, b in zip(one.records, two.records):
        assert a["key"] == b["key"] and a["status"] == b["status"] == "ok"
        _metrics_close(a["metrics"], b["metrics"], tol=0.0)


def test_a_sweep_resumes_without_repeating_a_finished_case(tmp_path, cluster):
    cases = _cases()
    address = cluster.scheduler_address
    first = sw.sweep(cases[:3], tmp_path, scheduler=address)
    assert (first.computed, first.cached) == (3, 0)
    store = sw.CaseStore(tmp_path)
    stamps = {c.key(first.code): store.path(c.key(first.code)).stat().st_mtime_ns for c in cases[:3]}
    second = sw.sweep(cases, tmp_path, scheduler=address)
    assert (second.computed, second.cached) == (len(cases) - 3, 3)
    assert {k: store.path(k).stat().st_mtime_ns for k in stamps} == stamps
    for a, b in zip(first.records, second.records[:3]):
        assert a == b
    # a record lost and one cut short by a kill: just those two run again
    store.path(second.records[4]["key"]).unlink()
    store.path(second.records[5]["key"]).write_text('{"key": "')
    third = sw.sweep(cases, tmp_path, scheduler=address)
    assert (third.computed, third.cached) == (2, len(cases) - 2)
    # nothing left to run: no cluster is needed
    assert sw.sweep(cases, tmp_path, scheduler="tcp://127.0.0.1:1").computed == 0


def test_an_interrupted_sweep_keeps_what_finished_and_resumes(tmp_path, cluster):
    cases = _cases()
    seen = []

    def interrupt(record):
        seen.append(record["key"])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.sweep(cases, tmp_path, scheduler=cluster.scheduler_address, on_record=interrupt)
    store = sw.CaseStore(tmp_path)
    kept = {p.stem: p.stat().st_mtime_ns for p in store.dir.glob("*.json")}
    assert seen and set(seen) <= set(kept) and len(kept) < len(cases)
    again = sw.sweep(cases, tmp_path, scheduler=cluster.scheduler_address)
    assert (again.computed, again.cached) == (len(cases) - len(kept), len(kept))
    assert {k: store.path(k).stat().st_mtime_ns for k in kept} == kept
    assert all(r["status"] == "ok" for r in again.records)


def test_failing_cases_are_reported_and_the_others_finish(tmp_path, cluster, monkeypatch):
    plant = tmp_path / "falling_delta.yaml"
    plant.write_text(DELTA_FAULT_PLANT)
    cases = [sw.Case("stadium", "idc", 1, duration=DURATION),
             sw.Case("stadium", "no_such_strategy", 1, duration=DURATION),       # raises in the controller
             *sw.build_cases(["delta_square"], ["pd_computed_torque"], [1], plants=[str(plant)], duration=1.0)]
    result = sw.sweep(cases, tmp_path / "out", scheduler=cluster.scheduler_address)
    ok, raised, fell = result.records
    assert ok["status"] == "ok"
    assert raised["status"] == "error" and "no_such_strategy" in raised["error"] and raised["metrics"] is None
    assert fell["status"] == "plant_error" and "left the workspace" in fell["error"]
    assert 0 < fell["steps"] < 500 and fell["metrics"]["tracking"]["e_xy_max_mm"] > 1.0
    sw.write_outputs(result, tmp_path / "out")
    with (tmp_path / "out" / "sweep.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "error", "plant_error"]
    assert "no_such_strategy" in rows[1]["error"] and rows[2]["plant"] == str(plant)
    assert "## Not ok: 2 case(s)" in (tmp_path / "out" / "sweep.md").read_text()
    # both are results of their inputs: kept, not run again
    assert sw.sweep(cases, tmp_path / "out", scheduler=cluster.scheduler_address).computed == 0
    # workers whose code differs from the client's refuse: failed, kept out of the cache
    monkeypatch.setattr(sw, "code_fingerprint", lambda: "0000000000000000")
    other = sw.sweep(cases[:1], tmp_path / "other", scheduler=cluster.scheduler_address)
    assert other.records[0]["status"] == "failed" and "CodeMismatchError" in other.records[0]["error"]
    assert not list((tmp_path / "other").glob("cases/*.json"))


def test_the_key_follows_every_input_and_the_plant_content(tmp_path):
    base = sw.Case("stadium", "idc", 1)
    key = base.key("c0de")
    assert key == sw.Case("stadium", "idc", 1).key("c0de")
    for other in (sw.Case("stadium_fast", "idc", 1), sw.Case("stadium", "gpc", 1), sw.Case("stadium", "idc", 2),
                  sw.Case("stadium", "idc", 1, duration=1.0), sw.Case("stadium", "idc", 1, faults=("locked:2@1.0",))):
        assert other.key("c0de") != key
    assert base.key("c0de") != base.key("beef")
    a, b = tmp_path / "a.yaml", tmp_path / "b" / "a.yaml"
    b.parent.mkdir()
    a.write_text("mechanism: crosshead\nseed: 1\n")
    b.write_text("mechanism: crosshead\nseed: 1\n")
    ka, kb = (sw.build_cases(["stadium"], ["idc"], [1], plants=[str(p)])[0].key("c0de") for p in (a, b))
    assert ka == kb != key                 # by content, not by path
    b.write_text("mechanism: crosshead\nseed: 1\ndeviations: {geometry_sigma: 1.0e-4}\n")
    assert sw.build_cases(["stadium"], ["idc"], [1], plants=[str(b)])[0].key("c0de") != ka


def test_plant_files_go_with_the_scenarios_of_their_mechanism(tmp_path):
    delta = tmp_path / "delta.yaml"
    delta.write_text("mechanism: delta_3prs\n")
    cases = sw.build_cases(["stadium", "delta_helix"], ["idc"], [1, 2], plants=["default", str(delta)])
    assert [(c.scenario, c.plant, c.seed) for c in cases] == [
        ("stadium", "", 1), ("stadium", "", 2), ("delta_helix", "", 1), ("delta_helix", "", 2),
        ("delta_helix", str(delta), 1), ("delta_helix", str(delta), 2)]
    with pytest.raises(sw.SweepError, match="is a delta_3prs plant, but none of the scenarios stadium"):
        sw.build_cases(["stadium"], ["idc"], [1], plants=[str(delta)])


@pytest.mark.parametrize("items, seeds", [(["1-3"], [1, 2, 3]), (["5"], [5]), (["1-2", "2-4", "9"], [1, 2, 3, 4, 9]),
                                          (["0-0"], [0])])
def test_seed_ranges(items, seeds):
    assert sw.parse_seeds(items) == seeds


@pytest.mark.parametrize("args, message", [
    (["--scenarios", "nowhere"], "unknown scenario 'nowhere'; valid: "),
    (["--scenarios", "stadium", "--strategies", "idc", "pid_magic"], "unknown strategy 'pid_magic'; valid: "),
    (["--scenarios", "stadium", "--seeds", "5-1"], "bad seed range '5-1': the end 1 is below the start 5"),
    (["--scenarios", "stadium", "--seeds", "a-b"], "bad seed 'a-b'"),
    (["--scenarios", "stadium", "--seeds", "-3"], "bad seed '-3'"),
    (["--scenarios", "stadium", "--duration", "-1"], "duration must be a positive number of seconds"),
    (["--scenarios", "stadium", "--workers", "0"], "--workers must be >= 1"),
    (["--scenarios", "stadium", "--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"],
     "with --scheduler the cluster has its own"),
    (["--scenarios", "stadium", "--scheduler", "localhost"], "--scheduler must be an address like tcp://HOST:PORT"),
    (["--scenarios", "stadium", "--plants", "no/such/plant.yaml"], "plant file no/such/plant.yaml: not found"),
])
def test_the_cli_refuses_bad_arguments_with_exit_code_2(tmp_path, capsys, args, message):
    code = main(["sweep", *args, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("crosshead sweep: ") and message in err
    assert not (tmp_path / "out").exists()


def test_run_case_refuses_other_code_and_reports_what_ran():
    case = sw.Case("stadium", "idc", 3, duration=0.1)
    with pytest.raises(sw.CodeMismatchError, match="the sweep expects 0123"):
        sw.run_case(case, code="0123")
    rec = sw.run_case(case, code=sw.worker_fingerprint())
    assert rec["status"] == "ok" and rec["steps"] == 50 and rec["mechanism"] == "crosshead", rec["error"]
    assert rec["key"] == case.key(sw.worker_fingerprint()) and rec["inputs"]["seed"] == 3


def test_a_fault_reaches_every_case_and_equals_the_same_plant_run_directly(tmp_path):
    from crosshead_bringup.harness import run
    from crosshead_controller.controller import ControllerSettings
    from crosshead_model.plant import load_plant
    from crosshead_planner.scenarios import plan_scenario

    cases = sw.build_cases(["stadium"], ["idc"], [1], duration=1.2, faults=["torque_loss:2@1.0"])
    record = sw.run_case(cases[0])
    assert record["status"] == "ok"
    plan = plan_scenario("stadium", period=0.002, start_time=0.2)
    faulty = run(load_plant(seed=1, faults=[{"kind": "torque_loss", "drive": 2, "time": 1.0}]), plan.trajectory,
                 ControllerSettings(strategy="idc"), duration=1.2)
    healthy = run(load_plant(seed=1), plan.trajectory, ControllerSettings(strategy="idc"), duration=1.2)
    got = record["metrics"]["tracking"]["e_xy_max_mm"]
    from crosshead_bringup.metrics import metrics
    assert got == pytest.approx(metrics(faulty)["tracking"]["e_xy_max_mm"], rel=1e-12)
    assert not (faulty.pose == healthy.pose).all()          # the fault does move the platform
    # the case records what the controller declared, and the outputs show it
    (declared,) = record["declared_faults"]
    assert (declared["kind"], declared["drive"]) == ("torque_loss", 2) and 1.0 < declared["time"] < 1.02
    row = sw.flat_row(record)
    assert row["declared_faults"].startswith("torque_loss:2@1.0")
    healthy_record = sw.run_case(sw.build_cases(["stadium"], ["idc"], [1], duration=1.2)[0])
    assert healthy_record["declared_faults"] == [] and sw.flat_row(healthy_record)["declared_faults"] == ""
    with pytest.raises(sw.SweepError, match="--fault torque_loss:5@1.0"):
        sw.build_cases(["stadium"], ["idc"], [1], faults=["torque_loss:5@1.0"])
