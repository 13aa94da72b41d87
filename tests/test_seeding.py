"""derive_seed: the one helper behind every derived random stream."""

import subprocess
import sys

from dualdiff3d_ns.seeding import derive_seed, loop_stream_seed


def test_streams_differ_and_repeat():
    seeds = {derive_seed(s, *keys) for s in (0, 1, 7) for keys in [(0,), (1,), (-1,), (0, 0), (0, 1), (1, 0)]}
    assert len(seeds) == 18
    assert derive_seed(3, 5, -2) == derive_seed(3, 5, -2)
    assert all(0 <= s < 2**63 for s in seeds)


def test_same_seed_in_another_process():
    code = "from dualdiff3d_ns.seeding import derive_seed; print(derive_seed(11, 4, -9, 2))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert int(out) == derive_seed(11, 4, -9, 2)


def test_the_loop_streams_keep_their_historical_seeds():
    """The committed RRO runs were drawn with these values (the loop's formulas before the helper existed)."""
    seed = 42
    assert loop_stream_seed(seed, 0, 3) == (seed * 1_000_003 + 15_485_863 * 3) % (2**63 - 1)
    assert loop_stream_seed(seed, 1, 2) == (seed * 1_000_003 + 15_485_863 * (-1 - 2)) % (2**63 - 1)
    assert loop_stream_seed(seed, 2, 4) == seed * 1_000_003 + 7919 * 5
    assert loop_stream_seed(seed, 3, 4) == seed * 1_000_003 + 7919 * 5 + 1
