"""Every rule that derives a seed, in one module: :func:`derive_seed` for new streams (refiner training), and
:func:`loop_stream_seed`, the RRO loop's historical formulas (mixing and rounds).

Python's ``hash()`` of strings differs between processes, and ``seed + k`` collides between streams; a derived seed
must depend only on its arguments, the same in every process, rank and run.
"""

from __future__ import annotations

_PRIME = 1_000_003
_MODULUS = 2**63 - 1  # torch.Generator.manual_seed takes any int below 2**64; this keeps it a positive int64


def derive_seed(seed: int, *keys: int) -> int:
    """A seed for the stream that ``keys`` name under the run's ``seed``: a polynomial in the keys, mod 2**63 − 1.

    Keys may be negative (they are reduced like any other); different key tuples give different seeds unless they
    agree modulo the modulus.
    """
    value = (int(seed) % _MODULUS * _PRIME + len(keys)) % _MODULUS  # the count: (k,) and (k, 0) differ
    for key in keys:
        value = (value * _PRIME + int(key)) % _MODULUS
    return value


def loop_stream_seed(seed: int, stream: int, key: int) -> int:
    """The seed of one of the RRO loop's four random streams (``rro.schedule.Stream``: 0 mixing slots, 1 mixing
    order, 2 PSF cameras, 3 refiner noise) under ``rro.seed``, keyed by block, pass or round.

    These are the loop's formulas from before :func:`derive_seed` existed, kept as they were so that every committed
    RRO run (docs/experiments/, benchmarks/cpu_results/) can be re-run bit for bit at a later commit.
    """
    if stream in (0, 1):  # mixing: slot blocks (key ≥ 0) and pool passes (their keys were -1 - pass)
        mix_key = key if stream == 0 else -1 - key
        return (int(seed) * _PRIME + 15_485_863 * mix_key) % _MODULUS
    if stream in (2, 3):  # a round's PSF cameras, and its refiner noise (the same seed + 1)
        return int(seed) * _PRIME + 7919 * (int(key) + 1) + (stream - 2)
    raise ValueError(f"unknown loop stream {stream}")
