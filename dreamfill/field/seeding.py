"""Seeds: every random stream of the field comes from one seed per pile or per machine."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SeedLike = int | np.random.SeedSequence | Sequence[int | np.random.SeedSequence]


def seed_sequences(seed: SeedLike, n: int) -> list[np.random.SeedSequence]:
    """N independent seed sequences.

    An int (or one SeedSequence) gives its first n children, so element i depends only on the
    seed and i; a sequence gives one per element (its length must be n). Passing
    `seed_sequences(s, n)[i]` to a batch of one reproduces element i of the batch of n.
    """
    if isinstance(seed, int | np.integer):
        return np.random.SeedSequence(int(seed)).spawn(n)
    if isinstance(seed, np.random.SeedSequence):
        return seed.spawn(n)
    seeds = list(seed)
    if len(seeds) != n:
        raise ValueError(f"got {len(seeds)} seeds for {n} elements")
    return [
        s if isinstance(s, np.random.SeedSequence) else np.random.SeedSequence(int(s))
        for s in seeds
    ]
