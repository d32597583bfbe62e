import pytest

from edge_omen.sequence.sample import write_sample_sequence


@pytest.fixture(scope="session")
def sample_dir(tmp_path_factory):
    """Three small labelled 2-camera sequences (20 keyframes at 2 Hz each)."""
    d = tmp_path_factory.mktemp("sequences")
    for i in range(3):
        write_sample_sequence(d / f"seq{i}.mcap", keyframes=20, seed=i)
    return d
