"""What crosses into and out of the Rust binding: scenario configs as JSON, episode tables as
numpy columns, and the listings of the Rust registries (policies, scenarios)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from . import _checks, _confmerge

#: Policy names, from the Rust registry (``confmerge_baselines::POLICIES``): the reference
#: conformal planner and its baselines. ``policies()`` gives their descriptions and parameters.
POLICIES = tuple(name for name, *_ in _confmerge.policies())

#: The first episode seed of a sweep (``confmerge_bench::SWEEP_SEED_BASE``): ``sweep(seeds=n)``
#: runs episode seeds ``SWEEP_SEED_BASE + i``, as the CLI's sweep and ``reproduce`` do.
SWEEP_SEED_BASE: int = _confmerge.SWEEP_SEED_BASE


def policies() -> list[dict[str, Any]]:
    """Every policy of the Rust registry: ``name``, ``description``, ``uses_eps`` and
    ``params`` (a dict of parameter name to ``(default, description)``)."""
    return [
        {"name": name, "description": text, "uses_eps": uses_eps, "params": {p: (d, t) for p, d, t in params}}
        for name, text, uses_eps, params in _confmerge.policies()
    ]


def default_config(scenario: str | None = None) -> dict[str, Any]:
    """The configuration of ``scenario`` (a name from ``scenarios()``; default ``"paper"``, the
    built-in defaults): every field of the Rust ``ScenarioConfig``."""
    return json.loads(_confmerge.scenario_config_json(scenario, "{}"))


def scenarios() -> list[dict[str, str]]:
    """The named scenarios of the Rust registry (``confmerge_env::PRESETS``): ``name``,
    ``gym_id``, ``description`` and ``sources``."""
    return [
        {"name": name, "gym_id": f"confmerge/RampMerge-{gym}-v0", "description": text, "sources": sources}
        for name, gym, text, sources in _confmerge.scenarios()
    ]


def _config_json(config: dict[str, Any], scenario: str | None = None) -> str:
    # The preset and the overrides are merged and validated in Rust; unknown keys raise ValueError.
    # numpy scalars are the numbers they hold; NaN and infinities are no config values (JSON
    # has no word for them).
    plain = _checks.plain(_checks.mapping("config", config))
    for key, value in plain.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"config field {key} must be finite, got {value}")
    return _confmerge.scenario_config_json(scenario, json.dumps(plain))


def _table(table: dict[str, Any]) -> dict[str, np.ndarray]:
    """An episode table from the binding as numpy columns; the seed column is uint64 (seeds
    reach 2**64 - 1, which float64 would round)."""
    return {name: np.asarray(column, dtype=np.uint64) if name == "seed" else np.asarray(column) for name, column in table.items()}
