"""Merge policies built in Rust (``make_policy``), the tools they are built from, and a whole
episode as a GIF (``record_video``)."""

from __future__ import annotations

import json
from typing import Any

import gymnasium
import numpy as np

from . import _checks, _confmerge
from ._binding import _config_json
from .envs import _rust_env

class Policy:
    """A merge policy built in Rust (``make_policy``). Call ``reset(env)`` after ``env.reset``
    and ``act(env)`` before every ``env.step``; it reads the coordinator's view of ``env``
    (every vehicle's position and speed), as the paper's CAV does, not the observation array.
    An env of another scenario than the policy's (other candidates, say) raises ``ValueError``."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    @property
    def name(self) -> str:
        return self._inner.name

    @property
    def infeasible_steps(self) -> int:
        return self._inner.infeasible_steps

    def reset(self, env: gymnasium.Env) -> None:
        self._inner.reset(_rust_env(env))

    def act(self, env: gymnasium.Env) -> np.ndarray:
        return self._inner.act(_rust_env(env))


def _tools(
    model_dir: str | None,
    config: dict[str, Any],
    scenario: str | None = None,
    shift: bool = False,
    predictor: Any = None,
    calibration: Any = None,
) -> Any:
    if predictor is not None:
        if model_dir is not None or _checks.flag("shift", shift):
            raise ValueError("predictor= replaces the model of model_dir (and a shift study): give one or the other")
        from .predictors import tools_with

        return tools_with(predictor, calibration, config, scenario)
    if calibration is not None:
        raise ValueError("calibration= goes with predictor=; the model of model_dir comes with its own calibration")
    return _confmerge.Tools(
        None if model_dir is None else str(model_dir), _config_json(config, scenario), _checks.flag("shift", shift)
    )


def make_policy(
    name: str,
    eps: float = 0.1,
    model_dir: str | None = None,
    params: dict[str, float] | None = None,
    scenario: str | None = None,
    shift: bool = False,
    predictor: Any = None,
    calibration: Any = None,
    **config: Any,
) -> Policy:
    """Builds policy ``name`` (one of ``POLICIES``) at miscoverage ``eps`` (used by the policies
    whose ``uses_eps``) from the trained model and calibration in ``model_dir`` (``model.json``
    and ``calibration.bin``, as written by ``confmerge reproduce``; by default the reference
    ones of the ``paper`` scenario that ship inside the package), with ``params`` over the
    defaults of its parameters (see ``policies()``), in ``scenario`` (see ``scenarios()``) with
    keyword arguments as config fields over it. A model made for another scenario raises
    ``ValueError`` unless ``shift=True`` (a shift study). Unknown names, parameters and invalid ``eps`` raise ``ValueError``; a missing model
    raises ``FileNotFoundError``. ``predictor`` and ``calibration`` put a predictor of one's own
    in the model's place (``confmerge.predictors``: an object with ``stream()`` or a built-in's
    name, and its ``confmerge.calibrate``)."""
    pairs = _param_pairs(params)
    return Policy(
        _tools(model_dir, config, scenario, shift, predictor, calibration).policy(name, _checks.number("eps", eps), pairs)
    )


def _param_pairs(params: Any) -> list[tuple[str, float]]:
    """A policy's ``params`` (a dict of name to number, or None) as the binding takes them; a
    switch may be given as a bool (``{"gate": True}`` is 1)."""
    return [
        (str(k), float(v) if isinstance(v, (bool, np.bool_)) else _checks.number(f"params[{k!r}]", v))
        for k, v in _checks.mapping("params", params).items()
    ]


def record_video(
    path: str,
    policy: str = "conformal",
    eps: float = 0.1,
    seed: int = 0,
    fps: float = 10.0,
    width: int = 960,
    height: int = 320,
    span: float = 100.0,
    show_modes: bool = False,
    model_dir: str | None = None,
    params: dict[str, float] | None = None,
    scenario: str | None = None,
    shift: bool = False,
    **config: Any,
) -> dict[str, Any]:
    """Runs one episode of ``policy`` (as in ``make_policy``) on episode seed ``seed`` (the seed
    of ``confmerge simulate --seed``) and writes it to ``path`` as an animated GIF: a frame as
    ``RampMergeEnv.render()`` draws it, with the plan of every step, every ``round(1 / (fps dt))``
    steps, playing in real time; the last frame holds 1.5 s. Only ``.gif`` is written (convert
    with ``ffmpeg -i episode.gif episode.mp4``). Returns the episode's row (the fields of the
    sweep table) with ``frames``. Bad sizes, frame rates or paths raise ``ValueError``."""
    pairs = _param_pairs(params)
    tools = _tools(model_dir, config, scenario, shift)
    frames, row = tools.video(
        str(policy),
        _checks.number("eps", eps),
        pairs,
        _checks.seed("seed", seed),
        str(path),
        _checks.number("fps", fps, positive=True),
        _checks.count("width", width, 1, _confmerge.MAX_RENDER_SIDE),
        _checks.count("height", height, 1, _confmerge.MAX_RENDER_SIDE),
        _checks.number("span", span, positive=True),
        _checks.flag("show_modes", show_modes),
    )
    return {**json.loads(row), "frames": frames}
