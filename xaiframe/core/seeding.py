"""Per-state seeds: make a randomised explainer's output depend only on its seed and the state.

Seeding each explanation from ``(random_state, bytes of x)`` instead of one
stream consumed in call order means ``explain(x)`` gives the same answer
whether it is called first, last or inside ``explain_batch`` — what
``check_explainer``'s determinism check and reproducible comparisons need.
"""
from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["state_seed"]


def state_seed(random_state: int, x: np.ndarray) -> int:
    """A 32-bit seed from the explainer's seed and the exact float64 bytes of the state."""
    digest = hashlib.blake2b(np.ascontiguousarray(x, dtype=np.float64).tobytes(), digest_size=8).digest()
    words = np.frombuffer(digest, dtype=np.uint32)
    return int(np.random.SeedSequence([int(random_state), *map(int, words)]).generate_state(1)[0])
