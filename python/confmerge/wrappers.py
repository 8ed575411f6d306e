"""Gymnasium wrappers of confmerge environments."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .envs import RampMergeEnv, _rust_env
from .policy import _tools

__all__ = ["SafetyShield"]


class SafetyShield(gymnasium.Wrapper):
    """A conformal safety shield around any agent (the Rust ``confmerge_baselines::Shield``).

    Every step the paper's planner runs beside the agent, with the predictor and the bound
    ``bound`` (a name of the bound registry: ``"conformal"``, ``"gaussian"``, ...) at miscoverage
    ``eps``. The agent's action passes when the planner stands behind it: a merge in this step
    lands in a slot that keeps eq. (5) against every HDV's bound, and any other action leads to
    a state from which a feasible plan still merges no later than the planner's own. Otherwise
    the planner's action is executed instead.

    ``info["shield_acted"]`` says whether the shield replaced the agent's action in the step,
    ``info["shield_action"]`` is the action executed; ``reset`` gives ``shield_acted=False``.
    The observation, reward and spaces are the wrapped env's, so a learner trains on the
    shielded env unchanged. ``model_dir`` and ``shift``, or ``predictor`` and ``calibration``, as
    in ``confmerge.make_policy`` (by default the reference model and calibration in the package)."""

    def __init__(
        self,
        env: gymnasium.Env,
        bound: str = "conformal",
        eps: float = 0.1,
        model_dir: str | None = None,
        shift: bool = False,
        predictor: Any = None,
        calibration: Any = None,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, RampMergeEnv):
            raise TypeError(f"SafetyShield wraps a RampMergeEnv, got {type(base).__name__}")
        tools = _tools(model_dir, base._config, base._scenario, shift, predictor, calibration)
        self._shield = tools.shield(str(bound), float(eps))

    @property
    def interventions(self) -> int:
        """Steps the shield replaced so far this episode."""
        return self._shield.interventions

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._shield.reset(_rust_env(self.env))
        return obs, {**info, "shield_acted": False}

    def step(self, action: Any):
        a = np.ascontiguousarray(np.asarray(action, dtype=np.float64))
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        executed, acted = self._shield.filter(_rust_env(self.env), a)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        return obs, reward, terminated, truncated, {**info, "shield_acted": acted, "shield_action": executed}
