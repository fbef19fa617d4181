"""An unintended change to any model's numerics fails here (tests/stamp_ms/models/golden.py says what is frozen)."""

import json

import numpy as np
import pytest

from tests.stamp_ms.models.golden import ARTIFACT, GOLDEN_CONFIGS, golden_numbers

REGEN = "if the change is intended, regenerate with `.venv/bin/python scripts/regen_golden.py` and commit " + str(ARTIFACT.name)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("golden")


@pytest.mark.parametrize("name", list(GOLDEN_CONFIGS))
def test_numerics_match_the_frozen_ones(name, workdir):
    want = json.loads(ARTIFACT.read_text())[name]
    got = golden_numbers(name, workdir)
    np.testing.assert_allclose(got["losses"], want["losses"], rtol=1e-4, atol=1e-7,
                               err_msg=f"tiny {name}'s first training losses changed; {REGEN}")
    np.testing.assert_allclose(got["actions"], want["actions"], rtol=1e-4, atol=1e-4,
                               err_msg=f"tiny {name}'s predicted actions changed; {REGEN}")
