"""Quality gates as tests: ruff over the whole tree (ruff.toml: the rule set, which also bans a
blanket ``# noqa``) and mypy on the model library (mypy.ini). Each fails with the tool's own
report."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _run(*args):
    return subprocess.run([str(a) for a in args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_finds_nothing_in_the_tree():
    proc = _run(BIN / "ruff", "check", "--no-cache", ".")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_mypy_finds_nothing_in_the_model_library():
    proc = _run(BIN / "mypy", "--config-file", "mypy.ini", "--cache-dir", ROOT / ".mypy_cache")
    assert proc.returncode == 0, proc.stdout + proc.stderr
