"""Rewrite tests/artifacts/golden_numerics.json: the frozen numerics of tiny stamp / flowpolicy / dp3.

  .venv/bin/python scripts/regen_golden.py

Run it only after a change that is meant to alter the models' numerics, and say so in the commit:
tests/stamp_ms/models/test_golden.py fails on any other change (what the numbers are: tests/stamp_ms/models/golden.py).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests package, which holds the definition

from stamp_ms.atomic_files import write_text_atomic
from tests.stamp_ms.models.golden import ARTIFACT, all_golden_numbers


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        numbers = all_golden_numbers(Path(tmp))
    write_text_atomic(ARTIFACT, json.dumps(numbers, indent=1) + "\n")
    for policy, n in numbers.items():
        print(f"{policy}: losses {', '.join(f'{x:.6g}' for x in n['losses'])}")
    print(f"wrote {ARTIFACT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
