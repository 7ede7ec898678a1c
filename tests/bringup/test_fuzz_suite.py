"""The whole suite under fuzzing: `crosshead run` as processes while bursts of malformed
messages on every input topic, repeated service calls and invalid parameter sets for every
node arrive from another process. Every node stays alive and keeps publishing, no invalid
parameter is accepted, the run completes and writes its report."""
import json

import pytest

from crosshead_bringup.fuzz import PARAMETER_NODES, TOPIC_INPUTS, run_fuzzed_suite


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_every_node_survives_bursts_of_malformed_input(tmp_path):
    result = run_fuzzed_suite(tmp_path / "run", duration=80.0, bursts=2, seed=3,
                              large_points=100_000, large_poses=10_000)
    assert result.exit_code == 0, result.stderr[-3000:]
    for topic, *_ in TOPIC_INPUTS:
        assert result.counts.messages[topic] > 0, topic
    for name in PARAMETER_NODES:
        assert result.counts.parameter_sets[name] > 20, name
    assert not result.counts.accepted_details, result.counts.accepted_details
    assert not +result.counts.parameter_unanswered, result.counts.parameter_unanswered   # each set was refused
    assert len(result.statuses) >= len(PARAMETER_NODES), result.statuses
    assert not result.not_taken, f"the run ended before these steps: {result.not_taken}"
    assert not any(result.silent_after.values()), result.silent_after     # and every node lived on
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert not report.get("partial", False)
    assert report["tracking"]["e_xy_max_mm"] is not None
