"""PolicyConfig.validate refuses numbers no training can use, wherever the config comes from: --policy-set, a study
file's variant, a checkpoint's stored config (from_dict)."""

import pytest

from stamp_ms.errors import StampError
from stamp_ms.models import make_config
from stamp_ms.models.config import PolicyConfig


@pytest.mark.parametrize("field, value, says", [
    ("cfm_delta_t", float("inf"), "must be finite"), ("ema_power", float("nan"), "must be finite"),
    ("cfm_delta_t", 0.9, r"cfm_delta_t \(--cfm-delta-t\) must be in \(0, 1/K\) = \(0, 0.5\) for K = cfm_segments = 2"),
    ("cfm_delta_t", 0.0, "must be in"), ("cfm_segment_weights", (1.0, float("inf")), "must be finite"),
    ("ema_max_decay", 1.0, "ema_max_decay in"), ("ema_power", 0.0, "ema_power must be > 0"),
    ("cfm_eps", 1.0, "cfm_eps in"), ("cfm_alpha", -1.0, "cfm_alpha must be >= 0"), ("cfm_segments", 0, ">= 1"),
])
def test_a_stored_config_with_an_unusable_number_is_refused(field, value, says):
    d = make_config("stamp", "tiny").to_dict()
    with pytest.raises(StampError, match=says):
        PolicyConfig.from_dict({**d, field: value})


def test_every_preset_passes():
    for policy in ("stamp", "flowpolicy", "dp3"):
        for preset in ("tiny", "small", "paper"):
            PolicyConfig.from_dict(make_config(policy, preset).to_dict())
