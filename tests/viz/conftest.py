import pytest

from tests.train.synthetic_shards import write_dataset


@pytest.fixture(scope="session")
def viz_dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("viz") / "out")
