"""SampleToInsertRatio: Reverb's semantics on the sample side, our non-blocking policy on inserts."""

from __future__ import annotations

import numpy as np
import pytest

from common.config.schema import TandemConfig
from common.replay.rate_limiter import SampleToInsertRatio


def test_sampling_blocked_until_min_size():
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=5.0)
    for _ in range(9):
        assert limiter.on_insert(1) == 0  # below min size Reverb holds nothing back
        assert not limiter.try_sample(1)
        assert limiter.max_samples_now() == 0 and not limiter.stats()["can_sample"]
    limiter.on_insert(1)
    assert limiter.stats()["can_sample"]
    assert limiter.stats()["samples_refused"] == 9


def test_window_boundaries_are_exact():
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=5.0)
    limiter.on_insert(10)
    # at min size the learner may run error_buffer samples ahead
    assert limiter.max_samples_now() == 5
    assert not limiter.try_sample(6)
    assert limiter.try_sample(5)
    assert not limiter.try_sample(1)
    assert limiter.stats()["balance"] == 5.0
    limiter.on_insert(1)  # each insert buys samples_per_insert samples
    assert limiter.max_samples_now() == 2
    assert limiter.try_sample(2) and limiter.max_samples_now() == 0
    # Reverb's insert side: inserts may run error_buffer samples' worth behind
    assert limiter.on_insert(5) == 0  # balance 5 - 2*5 = -5: on the edge
    assert limiter.on_insert(1) == 1  # one more: Reverb would hold it back (ours is stored, counted)
    assert limiter.stats()["insert_overrun"] == 1


@pytest.mark.parametrize("insert_share", [0.5, 0.9])
def test_the_balance_stays_in_the_window_whatever_the_actors_do(insert_share):
    """Inserts are never held back (the actors are remote), samples go through try_sample: the
    balance, Reverb's diff less the forgiven credit, never leaves [-error_buffer, +error_buffer]."""
    rng = np.random.default_rng(0)
    spi, min_size, eb = 4.0, 50, 64.0
    limiter = SampleToInsertRatio(spi, min_size, eb)
    for _ in range(5000):
        if rng.random() < insert_share:
            limiter.on_insert(int(rng.integers(1, 5)))
        else:
            limiter.try_sample(int(rng.integers(1, 32)))
        stats = limiter.stats()
        if stats["inserts"] >= min_size:
            assert -eb <= stats["balance"] <= eb
            diff = stats["samples"] - spi * (stats["inserts"] - min_size)
            assert stats["balance"] == pytest.approx(diff + stats["forgiven_samples"])
    stats = limiter.stats()
    assert stats["sample_overrun"] == 0
    assert stats["samples"] > 0 and stats["samples_refused"] > 0
    assert stats["insert_overrun"] > 0 and stats["forgiven_samples"] > 0  # both sides ran ahead at times


def test_inserts_running_ahead_are_counted_and_forgiven():
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=6.0)
    assert limiter.on_insert(10) == 0
    assert limiter.on_insert(3) == 0  # 6 samples of credit: exactly error_buffer
    assert limiter.on_insert(1) == 1  # beyond it: stored anyway, counted
    assert limiter.on_insert(100) == 100
    stats = limiter.stats()
    assert stats["inserts"] == 114 and stats["insert_overrun"] == 101
    assert stats["forgiven_samples"] == 202.0
    # the learner may sample, but only across the window: the backlog was forgiven
    assert limiter.stats()["can_sample"]
    assert limiter.stats()["balance"] == -6.0
    assert limiter.max_samples_now() == 12
    assert limiter.try_sample(12) and limiter.max_samples_now() == 0
    # after catching up the usual ratio applies
    limiter.on_insert(1)
    assert limiter.max_samples_now() == 2


def test_inserts_running_ahead_without_forgiveness_keep_credit():
    limiter = SampleToInsertRatio(2.0, 10, 6.0, forgive_insert_overrun=False)
    limiter.on_insert(13)
    assert limiter.on_insert(100) == 100
    assert limiter.stats()["forgiven_samples"] == 0.0
    assert limiter.max_samples_now() == 12 + 200
    assert limiter.on_insert(1) == 1


def test_partial_overrun_counts_only_the_grids_beyond_the_window():
    limiter = SampleToInsertRatio(2.0, 10, 6.0)
    limiter.on_insert(10)
    assert limiter.on_insert(5) == 2  # 3 fit (6 samples of credit), 2 beyond
    assert limiter.on_insert(10) == 10  # jumping past min size in one insert counts too
    fresh = SampleToInsertRatio(2.0, 10, 6.0)
    assert fresh.on_insert(20) == 7


def test_deletes_reopen_the_size_gate():
    limiter = SampleToInsertRatio(1.0, 5, 10.0)
    limiter.on_insert(5)
    assert limiter.stats()["can_sample"]
    limiter.on_delete(1)
    assert not limiter.stats()["can_sample"] and not limiter.try_sample(1)
    assert limiter.stats()["size"] == 4


def test_parameters_and_config():
    for args in ((0.0, 10, 5.0), (2.0, 0, 5.0), (4.0, 10, 3.0), (float("nan"), 1, 5.0)):
        with pytest.raises(ValueError):
            SampleToInsertRatio(*args)
    limiter = SampleToInsertRatio(1.0, 1, 1.0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError):
            limiter.on_insert(bad)
    config = TandemConfig()
    config.buffer.samples_per_insert_tolerance = 1.0  # narrower than a batch: widened to one
    limiter = SampleToInsertRatio.from_config(config)
    assert limiter.samples_per_insert == config.buffer.samples_per_insert
    assert limiter.min_size_to_sample == config.buffer.min_size_to_sample
    assert limiter.error_buffer == max(config.discriminator.batch_size, config.buffer.samples_per_insert)
    assert set(limiter.stats()) >= {"inserts", "samples", "insert_overrun", "samples_refused", "balance"}
