"""Shared test helpers: `store_child` (the crash-test child's stream) is importable by tests."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
