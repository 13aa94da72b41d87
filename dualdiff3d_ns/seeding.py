"""One seed helper for every derived random stream (refiner training, the RRO loop's mixing and rounds).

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
