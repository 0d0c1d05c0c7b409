"""The reader's own chunk merge gives exactly mcap's order: log time, then place in the file."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from rt_estimator.recording.reader import read_raw


def test_chunk_merge_is_mcaps_order(tmp_path):
    # Small chunks, log times out of order and often equal: chunks overlap in time and ties
    # must fall back on the place in the file, as mcap orders them.
    path = tmp_path / "shuffled.mcap"
    rng = np.random.default_rng(3)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=700)
        w.start()
        ids = [w.register_channel(f"lpm/{p}/markers", "json", 0) for p in ("a", "b", "c")]
        t = 1_000
        for i in range(3000):
            t += int(rng.integers(-40, 60))
            w.add_message(ids[i % 3], max(t, 0), f"{i}".encode(), i)
        w.finish()
    with open(path, "rb") as f:
        r = make_reader(f)
        assert sum(1 for _ in r.get_summary().chunk_indexes) > 20
        want = [(c.topic, m.data, m.log_time) for _, c, m in r.iter_messages()]
        tail = [(c.topic, m.data, m.log_time) for _, c, m in r.iter_messages(
            topics=["lpm/b/markers"], starting_at=want[1500][2])]  # fmt: skip
    got = [(m.topic, m.payload, m.log_time_ns) for m in read_raw(path)]
    assert got == want
    assert [m[1] for m in got] != sorted((m[1] for m in got), key=int)  # really reordered
    later = read_raw(path, "lpm/b/markers", start_ns=want[1500][2])
    got = [(m.topic, m.payload, m.log_time_ns) for m in later]
    assert got == tail and tail
