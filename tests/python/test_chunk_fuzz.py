"""The Ray executor's chunk cache under damaged files: a chunk read back is either exactly the
one saved or refused (``None``, so the chunk runs again); never an exception, never other
values. CI runs a few hundred cases; the documented long run is

    CONFMERGE_FUZZ_CASES=100000 python -m pytest tests/python/test_chunk_fuzz.py
"""

import os

import numpy as np

import confmerge
from confmerge import distributed

CASES = int(os.environ.get("CONFMERGE_FUZZ_CASES", "300"))


def same(a, b):
    return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def test_damaged_chunks_are_refused_or_exact(tmp_path):
    seeds = [10_000_000, 10_000_001, 10_000_002]
    table = confmerge.sweep(["naive", "conformal"], eps=[0.1], seeds=seeds)
    uses_eps = {"naive": False, "conformal": True}
    expected = distributed._job_rows(["naive", "conformal"], [0.1], seeds, uses_eps, list(table))
    path = tmp_path / "chunk0.npz"
    distributed._save(path, table, "stamp")
    original = path.read_bytes()
    loaded = distributed._load(path, "stamp", expected)
    assert loaded is not None and all(same(loaded[k], table[k]) for k in table)
    assert distributed._load(path, "another job", expected) is None
    rng = np.random.default_rng(0)
    accepted = 0
    for _ in range(CASES):
        damaged = bytearray(original)
        kind = rng.integers(4)
        if kind == 0:  # flip bytes
            for at in rng.integers(0, len(damaged), rng.integers(1, 9)):
                damaged[at] ^= int(rng.integers(1, 256))
        elif kind == 1:  # truncate
            damaged = damaged[: rng.integers(0, len(damaged))]
        elif kind == 2:  # overwrite a run with one byte
            at, n = rng.integers(0, len(damaged)), rng.integers(1, 64)
            damaged[at : at + n] = bytes([int(rng.integers(256))]) * len(damaged[at : at + n])
        else:  # duplicate a slice
            at, n = rng.integers(0, len(damaged)), rng.integers(1, 256)
            damaged[at:at] = damaged[at : at + n]
        path.write_bytes(bytes(damaged))
        loaded = distributed._load(path, "stamp", expected)
        if loaded is not None:
            accepted += 1
            assert loaded.keys() == table.keys()
            for k in table:
                assert same(loaded[k], table[k]), k
    # Damage in a zip's padding or unused header fields can leave the content intact; most
    # damage is refused.
    assert accepted < CASES // 2, accepted
