#!/usr/bin/env bash
# Make sure .venv at the repository root holds everything the suite needs.
#
#   tools/ensure_venv.sh          (run.sh and test.sh call it; safe to run by hand)
#
# First run: creates .venv with python3 (or $PYTHON), installs requirements.txt, then
# every package folder in editable mode, so the console scripts of DESIGN §2 land in
# .venv/bin and code edits take effect without reinstalling. About a minute.
# Later runs: a stamp keyed on requirements.txt, the packaging files and this script
# makes it a no-op until one of them changes.
#
# Why editable installs keep their scripts in .venv/bin although every setup.cfg says
# install_scripts=$base/lib/<pkg> (the layout colcon and `ros2 run` need): pip only
# honours setup.cfg's [develop]/[install] when it falls back to the legacy
# `setup.py develop`, which it does for a project without pyproject.toml built without
# isolation. Then the scripts go to .venv/lib/<pkg>/. `--use-pep517` forces the PEP 660
# editable wheel instead, whose console scripts pip writes to .venv/bin itself.
# `--no-build-isolation` builds with the pinned setuptools/wheel of requirements.txt
# rather than downloading the newest setuptools for every package.
# `editable_mode=compat` puts each package folder on sys.path through a .pth file. The
# default (an import hook run after the normal path search) loses to the repository
# root on sys.path (python -m pytest from the root): there crosshead_model/, without
# __init__.py, is picked up as an empty namespace package before the hook is asked.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.crosshead-install-stamp"
LOG="$VENV/ensure_venv.log"
PYTHON="${PYTHON:-python3}"

say() { echo "[ensure_venv] $*"; }

mapfile -t FOLDERS < <("$PYTHON" "$ROOT/tools/suite_packages.py" list)
if [[ ${#FOLDERS[@]} -eq 0 ]]; then
    say "found no package folders (tools/suite_packages.py list failed or printed nothing)"
    exit 1
fi

# Everything that decides what gets installed (the stamp lives and dies with .venv).
stamp_key() {
    {
        for file in "$ROOT/requirements.txt" "$ROOT/tools/ensure_venv.sh" \
                    "$ROOT/tools/suite_packages.py"; do
            sha256sum "$file"
        done
        for folder in "${FOLDERS[@]}"; do
            sha256sum "$folder/package.xml" "$folder/setup.py" "$folder/setup.cfg"
        done
    } | sha256sum | cut -d' ' -f1
}

link_share() {
    # Cheap, so it runs every time: new launch or params files show up at once.
    "$VENV/bin/python" "$ROOT/tools/suite_packages.py" link-share "$VENV" >>"$LOG" 2>&1 || {
        say "linking share files failed; last lines of $LOG:"; tail -n 20 "$LOG"; exit 1; }
}

run_logged() {
    # Run a command with its output in $LOG; show the tail of the log when it fails.
    if ! "$@" >>"$LOG" 2>&1; then
        say "failed: $*"
        say "last lines of $LOG:"
        tail -n 30 "$LOG"
        exit 1
    fi
}

# Two scripts starting at once (test.sh and run.sh) must not install over each other.
LOCK="${TMPDIR:-/tmp}/crosshead-ensure-venv-$(echo "$ROOT" | sha256sum | cut -c1-12).lock"
if command -v flock >/dev/null 2>&1; then
    exec 9>"$LOCK"
    flock 9
fi

KEY="$(stamp_key)"
if [[ -x "$VENV/bin/python" && -f "$STAMP" && "$(cat "$STAMP")" == "$KEY" ]] \
        && "$VENV/bin/python" -c '' 2>/dev/null; then
    link_share
    exit 0
fi

START=$SECONDS
WHY="requirements.txt or a package's packaging files changed"
if [[ -x "$VENV/bin/python" ]] && ! "$VENV/bin/python" -c '' 2>/dev/null; then
    say "$VENV is broken (its python does not start); recreating it"
    rm -rf "$VENV"
fi
if [[ ! -x "$VENV/bin/python" ]]; then
    say "creating $VENV with $("$PYTHON" --version 2>&1) ($(command -v "$PYTHON"))"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || {
        say "need Python >= 3.10, $PYTHON is older; set PYTHON=/path/to/python3.x"; exit 1; }
    "$PYTHON" -m venv "$VENV"
    WHY="first time: about a minute"
fi
: >"$LOG"

say "installing requirements.txt ($WHY; log: .venv/ensure_venv.log)"
run_logged "$VENV/bin/python" -m pip install --disable-pip-version-check \
    -r "$ROOT/requirements.txt"

EDITABLE=()
for folder in "${FOLDERS[@]}"; do
    EDITABLE+=(-e "$folder")
done
say "installing ${#FOLDERS[@]} suite packages in editable mode"
run_logged "$VENV/bin/python" -m pip install --disable-pip-version-check --no-deps \
    --no-build-isolation --use-pep517 --config-settings editable_mode=compat \
    "${EDITABLE[@]}"

link_share
echo "$KEY" >"$STAMP"
say "ready in $((SECONDS - START)) s"
