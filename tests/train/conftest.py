import pytest

from tests.conftest import run_cli


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    """Two real reach demos with 128-point clouds: one in mask/train, one in mask/valid."""
    out = tmp_path_factory.mktemp("train_data") / "reach128.h5"
    r = run_cli("collect", "--task", "reach", "--episodes", "2", "--max-steps", "100", "--num-points", "128",
                "--valid-fraction", "0.5", "--out", out)
    assert r.returncode == 0, r.stderr
    return out
