"""Your own arrival-time predictor on the benchmark: ``calibrate`` scores it with the harness's
split-conformal code, ``open_loop_coverage`` measures its bounds on the test episodes, and
``make_policy`` / ``sweep`` / ``evaluate`` run any planner of the registry on it in closed loop
(``predictor=..., calibration=...``).

A predictor is an object with ``stream()``, returning a fresh per-episode state with
``reset(num_hdvs)`` and ``step(obs) -> times``: ``obs`` is ``(n, 8)`` float64, the observation
``o_n(t)`` of every HDV in view this step (front of the platoon first; the paper's
``(x_{n-1}, x_n, x_{n+1}, x_c)`` with ``x = (p, v)``, as ``confmerge_env::World::hdv_observation``
gives it: 0 the leader's position m, 1 its speed m/s, 2 the HDV's own position, 3 its speed, 4
the follower's position, 5 its speed, 6 the CAV's position, 7 its speed; a missing neighbour is a
virtual vehicle 250 m away at the HDV's speed), ``times``
is ``(n, len(candidates))``: each HDV's predicted time to arrival at each candidate, s. It may
keep what it needs of the history (the shipped LSTM keeps one hidden state per HDV). With
inflow, ``obs`` can hold more rows than the step before: the new HDVs are appended at the end
and start fresh. A stateless predictor returns itself from ``stream()``. ``name`` (optional)
labels it. Open loop, each trajectory is fed step by step, all of them as one batch.

The Rust predictors are there by name: ``"constant-velocity"`` and ``"lstm"`` (the reference
model in the package); ``ReferenceStream`` is the LSTM's stream with this face, for predictors
built on it.
"""

from __future__ import annotations

import numbers
from typing import Any, Protocol

import numpy as np

from . import _checks, _confmerge
from ._binding import _config_json

__all__ = ["Calibration", "Predictor", "PredictorStream", "ReferenceStream", "calibrate", "conformal_bound", "open_loop_coverage"]

def conformal_bound(scores: Any, eps: float) -> float:
    """The split-conformal bound of ``scores`` (any sequence of numbers) at miscoverage ``eps``:
    the ``ceil((K+1)(1-eps))``-th smallest, ``inf`` when that rank exceeds ``K``. NaN scores
    and ``eps`` outside ``(0, 1)`` raise ``ValueError``."""
    return _confmerge.conformal_bound(_checks.numbers_array("scores", scores), _checks.number("eps", eps))


#: A calibration set: ``Calibration.load(path)``, ``Calibration.reference()`` (the package's),
#: ``save(path)`` (``calibration.bin``), ``trajectories``, ``num_candidates``, ``checksum``.
Calibration = _confmerge.Calibration
#: The shipped LSTM's stream with the Python stream's face (``reset``, ``step``).
ReferenceStream = _confmerge.ReferenceStream


class PredictorStream(Protocol):
    """One episode's state of a predictor."""

    def reset(self, num_hdvs: int) -> None: ...

    def step(self, obs: np.ndarray) -> np.ndarray: ...


class Predictor(Protocol):
    """An arrival-time predictor (see the module doc)."""

    def stream(self) -> PredictorStream: ...


def _count(name: str, value: Any, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
        raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    return int(value)


def calibrate(predictor: Any, scenario: str | None = None, episodes: int = 500, pool_min: int = 0, **config: Any) -> Any:
    """Calibrates ``predictor`` (an object with ``stream()``, or ``"constant-velocity"`` /
    ``"lstm"``) on ``episodes`` calibration episodes of ``scenario`` (one HDV of each, chosen by
    the episode's seed, as command 1's calibration split; disjoint from the test episodes and the
    sweep's seeds): its signed residuals per step and candidate, the late cells of the symmetric
    bounds pooled to ``pool_min`` scores, and the platoon maxima of the same episodes for the
    joint bound; stamped with the scenario. Returns a ``Calibration`` (``save`` writes
    ``calibration.bin``). A predictor that raises, or returns the wrong shape or a non-finite time,
    raises here."""
    return _confmerge.calibrate(predictor, _config_json(config, scenario), _count("episodes", episodes, 1), _count("pool_min", pool_min, 0))


def open_loop_coverage(
    predictor: Any,
    calibration: Any,
    eps: float = 0.1,
    bound: str = "conformal",
    scenario: str | None = None,
    episodes: int = 100,
    **config: Any,
) -> dict[str, float]:
    """Open-loop coverage of ``predictor``'s bound ``bound`` at ``eps`` from ``calibration`` on
    ``episodes`` test episodes of ``scenario`` (one HDV of each, never calibrated on): ``coverage``
    (the share of step x candidate cells whose interval holds the true arrival, as
    ``results/coverage.csv``), ``cells``, ``mean_width`` s and ``infinite_cells``."""
    covered, cells, width, infinite = _confmerge.open_loop_coverage(
        predictor, calibration, _config_json(config, scenario), _count("episodes", episodes, 1), str(bound), float(eps)
    )
    return {"coverage": covered / cells if cells else float("nan"), "cells": cells, "mean_width": width, "infinite_cells": infinite}


def _calibration(calibration: Any) -> Any:
    if isinstance(calibration, _confmerge.Calibration):
        return calibration
    if isinstance(calibration, (str, bytes)) or hasattr(calibration, "__fspath__"):
        import os

        return _confmerge.Calibration.load(os.fspath(calibration))
    raise TypeError(f"calibration must be a confmerge.Calibration or the path of a calibration.bin, got {type(calibration).__name__}")


def identity(predictor: Any) -> str | None:
    """What names ``predictor`` in fingerprints (the caches' keys): a built-in's name, or the
    object's ``identity`` attribute (its version, its weights' hash); ``None`` for a Python
    predictor without one, which is opaque and so never cached."""
    if isinstance(predictor, str):
        return predictor
    own = getattr(predictor, "identity", None)
    return None if own is None else f"{type(predictor).__module__}.{type(predictor).__qualname__}:{own}"


def tools_with(predictor: Any, calibration: Any, config: dict[str, Any], scenario: str | None) -> Any:
    """The tools whose planners predict with ``predictor`` and ``calibration``."""
    if calibration is None:
        raise ValueError("a predictor needs its calibration: calibration=confmerge.calibrate(predictor, ...)")
    name = identity(predictor) or f"{type(predictor).__qualname__}@{id(predictor)}"
    return _confmerge.Tools.with_predictor(predictor, _calibration(calibration), _config_json(config, scenario), name)
