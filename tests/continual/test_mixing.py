"""The stage-2 sampler: a quarter of the samples from the replay buffer, every new clip once per epoch."""

from __future__ import annotations

import pytest

from edge_omen.continual.mixing import ReplayMixSampler


def _clips(sequences: range, per: int) -> list[tuple[int, int]]:
    return [(s, 8 * k) for s in sequences for k in range(per)]


@pytest.mark.parametrize("n_new_seq,n_replay_seq,batch", [(20, 30, 2), (7, 3, 2), (12, 30, 4), (5, 1, 1)])
def test_replay_fraction_is_a_quarter(n_new_seq, n_replay_seq, batch):
    new, replay = _clips(range(n_new_seq), 5), _clips(range(100, 100 + n_replay_seq), 5)
    sampler = ReplayMixSampler(new, replay, batch, 0.25, seed=1)
    for epoch in range(3):
        batches = sampler.batches(epoch)
        flat = [c for b in batches for c in b]
        share = sum(c[0] >= 100 for c in flat) / len(flat)
        assert abs(share - 0.25) <= 0.03, share
        assert sorted(c for c in flat if c[0] < 100) == sorted(new)  # each new clip exactly once
        assert all(len(b) == batch for b in batches[:-1])
        first_half = [c for b in batches[:len(batches) // 2] for c in b]
        assert abs(sum(c[0] >= 100 for c in first_half) - 0.25 * len(first_half)) <= 1  # spread evenly, not bunched


def test_deterministic_per_epoch_and_seed():
    new, replay = _clips(range(10), 4), _clips(range(100, 104), 4)
    a, b = ReplayMixSampler(new, replay, 2, seed=0), ReplayMixSampler(new, replay, 2, seed=0)
    assert a.batches(0) == b.batches(0) and a.batches(0) != a.batches(1)
    assert ReplayMixSampler(new, replay, 2, seed=5).batches(0) != a.batches(0)


def test_without_a_buffer_it_is_the_new_data_alone():
    new = _clips(range(3), 4)
    batches = ReplayMixSampler(new, [], 2).batches(0)
    assert sorted(c for b in batches for c in b) == sorted(new)
    with pytest.raises(ValueError, match="both new and replay"):
        ReplayMixSampler(new, new, 2)
