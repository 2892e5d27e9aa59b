"""``rp2build.progress``: a bar made in a pool worker relays its counts, and nothing is patched."""

from __future__ import annotations

import queue

import tqdm.auto

from rp2build import progress
from rp2build.progress import tqdm as bar


def test_bars_relay_their_counts_once_a_worker_sets_a_queue():
    sink: queue.Queue = queue.Queue()
    try:
        progress.relay_to(sink)
        assert list(bar(range(3), desc="frames")) == [0, 1, 2]
        manual = bar(total=10)
        manual.update(4)
        manual.close()
        counts = [sink.get_nowait() for _ in range(sink.qsize())]
        assert counts == [1, 1, 1, 4]
        progress.relay_to(None)  # a Dask worker: dropped
        assert list(bar(range(2))) == [0, 1] and sink.empty()
    finally:
        progress.relay_to(progress._OFF)
    assert tqdm.auto.tqdm is not bar and issubclass(bar, tqdm.auto.tqdm)  # tqdm itself is untouched


def test_without_a_relay_it_is_tqdm(capsys):
    with bar(total=2, disable=False) as b:
        b.update(2)
        assert b.n == 2
    assert "2/2" in capsys.readouterr().err
