"""Seeded randomness for one purpose of one pouch: the same in every run, machine and process."""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["derive_rng"]


def derive_rng(seed: int, *keys: str | int) -> np.random.Generator:
    """A generator for one purpose of one pouch: stable across runs, machines and processes."""
    words = [k if isinstance(k, int) else zlib.crc32(k.encode()) for k in keys]
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))
