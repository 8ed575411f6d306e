"""The closed-loop sweep: every policy x eps x seed, rayon-parallel in Rust (or as Ray tasks)."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _checks, _confmerge
from ._binding import SWEEP_SEED_BASE, _table
from .policy import _tools

def sweep(
    policies: list[str],
    eps: list[float] = (0.1, 0.05, 0.01),
    seeds: Any = 100,
    model_dir: str | None = None,
    scenario: str | None = None,
    shift: bool = False,
    executor: str = "local",
    ray_options: dict[str, Any] | None = None,
    predictor: Any = None,
    calibration: Any = None,
    **config: Any,
) -> dict[str, np.ndarray]:
    """The closed-loop sweep (rayon-parallel in Rust, GIL released): every policy x eps x seed;
    returns the episode table as a dict of numpy arrays, one per field of the Rust ``EpisodeRow``
    (``policy`` an array of str; ``eps`` NaN for policies without one), which
    ``pandas.DataFrame(table)`` turns into a frame. ``seeds`` is a count ``n`` (the episode seeds
    ``SWEEP_SEED_BASE + i`` for ``i < n``, those of ``confmerge sweep --seeds n`` and of
    ``results/episodes.csv``) or an iterable of episode seeds; ``env.reset(seed=s)`` replays
    the row with seed ``s``; ``policies`` and ``eps`` accept lists, tuples and arrays;
    ``model_dir`` as in ``make_policy`` (by default the reference model in the package).
    ``executor="ray"`` runs it as Ray tasks over seed chunks (``confmerge.distributed``: the same
    table, value for value); ``ray_options`` are its ``chunk_size``, ``num_cpus``,
    ``max_retries`` and ``cache_dir``. ``predictor`` and ``calibration`` as in ``make_policy``
    (local only: a Python predictor's calls hold the interpreter's lock, so its episodes run one
    at a time)."""
    seed_list = _checks.seeds("seeds", seeds, SWEEP_SEED_BASE)
    names = _checks.names("policies", policies)
    # An empty eps list is a sweep of the policies without one; with a policy that takes eps
    # it would run nothing of it, silently.
    uses_eps = {name: uses for name, _, uses, _ in _confmerge.policies()}
    eps_list = _checks.probabilities("eps", eps, allow_empty=not any(uses_eps.get(n, False) for n in names))
    _checks.flag("shift", shift)
    if executor not in ("local", "ray"):
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}")
    if executor == "ray" and predictor is not None:
        raise ValueError("predictor= runs on the local executor")
    if executor == "ray" and seed_list:
        from . import distributed

        return distributed.sweep(names, eps_list, seed_list, model_dir, config, scenario, shift, **(ray_options or {}))
    table = _tools(model_dir, config, scenario, shift, predictor, calibration).sweep(names, eps_list, seed_list)
    return _table(table)
