"""Calibration tests: make the suite's packages importable from the source tree when the
editable installs are not in the virtual environment (they take precedence when they are)."""

import importlib.util
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[2]
for _package, _folder in (("crosshead_model", "crosshead_model"), ("crosshead_calibration", "calibration_node")):
    if importlib.util.find_spec(_package) is None:
        sys.path.insert(0, str(_ROOT / _folder))
