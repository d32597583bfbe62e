import pytest

from edge_omen.store.store import Store


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "store", quota_bytes=10**9)
    yield s
    s.close()
