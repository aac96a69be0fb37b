"""The evaluation tests' shared helpers (eval_flight_support) are importable as modules."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
