import numpy as np
import torch

from stamp_ms.data import MinMaxNormalizer


def test_maps_to_unit_range_and_back(tmp_path):
    x = np.random.default_rng(0).normal(size=(500, 5)) * [1, 10, 0.1, 3, 2] + [0, 5, -2, 1, 0]
    x[:, 4] = 3.0  # a constant channel
    norm = MinMaxNormalizer.fit(x)
    y = norm.normalize(torch.as_tensor(x, dtype=torch.float32))
    assert torch.allclose(y[:, :4].min(0).values, torch.full((4,), -1.0), atol=1e-6)
    assert torch.allclose(y[:, :4].max(0).values, torch.full((4,), 1.0), atol=1e-6)
    assert torch.all(y[:, 4] == 0)
    back = norm.unnormalize(y)
    assert torch.allclose(back, torch.as_tensor(x, dtype=torch.float32), atol=1e-4)
    norm.save(tmp_path / "n.pt")
    loaded = MinMaxNormalizer.load(tmp_path / "n.pt")
    assert torch.equal(loaded.normalize(back), norm.normalize(back))
    # and it rides in a state_dict
    fresh = MinMaxNormalizer(5)
    fresh.load_state_dict(norm.state_dict())
    assert torch.equal(fresh.high, norm.high)


def test_refuses_nan():
    import pytest

    with pytest.raises(ValueError, match="NaN"):
        MinMaxNormalizer.fit(np.array([[1.0], [np.nan]]))
