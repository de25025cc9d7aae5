#!/usr/bin/env bash
# Rewrite .ci/constraints.txt with the newest releases that `pip install '.[test]'` picks today, from
# a fresh virtual environment (so nothing already installed here leaks into the pins). Run it on
# purpose, then run the suite with the new pins (`CI=true bash .ci/run`) before committing them.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(mktemp -d)/venv"
python -m venv "$venv"
"$venv/bin/pip" install -q --upgrade pip
PIP_CONSTRAINT= "$venv/bin/pip" install -q '.[test]'
{
    echo "# Known-good versions of everything \`pip install -e '.[test]'\` brings, for CI (.ci/run installs"
    echo "# with these as constraints). Refreshed on purpose by scripts/refresh_constraints.sh, never by"
    echo "# CI itself: see the README's \"Refreshing CI's pinned versions\". pyproject.toml keeps the ranges."
    "$venv/bin/pip" freeze --all --exclude tcsm --exclude pip  # --all: setuptools, which the tests use
} > .ci/constraints.txt
rm -rf "$(dirname "$venv")"
git --no-pager diff --stat -- .ci/constraints.txt
