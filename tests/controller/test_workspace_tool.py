"""The workspace tool: anti-backlash regions (LP and null-space test agree) and PNG output."""
import numpy as np
import pytest

from crosshead_controller.workspace_tool import antibacklash_region, main
from crosshead_model.geometry import load_robot

GEOMETRY = load_robot().geometry
AXIS = np.linspace(-0.28, 0.28, 15)


@pytest.mark.parametrize("sign", [(1, -1, 1, -1), (1, -1, 1, 1)])
def test_lp_and_null_space_test_give_the_same_region(sign):
    lp = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.2, sign, method="lp")
    null = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.2, sign, method="null")
    clear = np.abs(np.nan_to_num(lp.margin)) > 1e-6
    np.testing.assert_array_equal(lp.inside[clear], null.inside[clear])
    assert not lp.inside[~lp.reachable].any()


def test_regions_of_the_default_robot():
    """The alternating pattern holds around home (the opposite legs pull against each other),
    but not out to the edge of the reachable workspace; (1, -1, 1, 1) nowhere near home."""
    alt = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.0, (1, -1, 1, -1), method="null")
    centre = (AXIS.size // 2, AXIS.size // 2)
    assert alt.inside[centre] and 0.5 < alt.inside_fraction < 1.0
    other = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.0, (1, -1, 1, 1), method="null")
    assert not other.inside[centre] and other.inside_fraction < 0.1


def test_a_given_force_with_the_drive_limit_shrinks_the_region():
    every = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.0, (1, -1, 1, -1), method="null")
    small = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.0, (1, -1, 1, -1), force=(5.0, 0.0, 0.0),
                                min_magnitude=0.5, limit=15.0)
    big = antibacklash_region(GEOMETRY, AXIS, AXIS, 0.0, (1, -1, 1, -1), force=(120.0, 0.0, 0.0),
                              min_magnitude=0.5, limit=15.0)
    assert small.inside.sum() >= every.inside.sum() * 0.9
    assert big.inside.sum() < small.inside.sum()


def test_main_writes_pngs(tmp_path, capsys):
    ab = tmp_path / "ab.png"
    cond = tmp_path / "cond.png"
    assert main(["antibacklash", "--sign", "1", "-1", "1", "-1", "--grid", "9", "--method", "null",
                 "--out", str(ab)]) == 0
    assert main(["conditioning", "--grid", "9", "--out", str(cond)]) == 0
    for path in (ab, cond):
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    assert "admissible on" in capsys.readouterr().out


def test_main_refuses_bad_input(tmp_path, capsys):
    assert main(["antibacklash", "--sign", "1", "0", "1", "-1", "--grid", "5", "--out",
                 str(tmp_path / "x.png")]) == 2
    assert "+1 or -1" in capsys.readouterr().err
    assert main(["conditioning", "--grid", "1", "--out", str(tmp_path / "y.png")]) == 2
