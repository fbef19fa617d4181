"""docs/baselines.md is what scripts/policy_defaults.py makes of the code's configs, so it cannot drift from them."""

import importlib.util
from pathlib import Path

from tests.conftest import REPO


def test_the_committed_defaults_table_is_generated_from_the_configs():
    spec = importlib.util.spec_from_file_location("policy_defaults", Path(REPO) / "scripts" / "policy_defaults.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.DOC.read_text(encoding="utf-8") == script.render(), "docs/baselines.md is out of date: run scripts/policy_defaults.py"
