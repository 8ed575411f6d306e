"""RLlib registration: RLlib looks environments up in Ray's registry, not Gymnasium's.

    import confmerge.rllib
    name = confmerge.rllib.register()                  # "confmerge/RampMerge-v0"
    config = PPOConfig().environment(name, env_config={"flat_observation": True})

Needs Ray (``pip install confmerge[ray]`` or ``ray[rllib]``); importing this module does not.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium

from ._binding import scenarios

__all__ = ["register"]


def register(gym_id: str = "confmerge/RampMerge-v0", name: str | None = None, **kwargs: Any) -> str:
    """Registers ``gym_id`` (``confmerge/RampMerge-v0`` or a scenario's id, see
    ``confmerge.scenarios()``) with Ray's registry under ``name`` (default: ``gym_id``) and
    returns the name. RLlib's ``env_config`` becomes keyword arguments of ``gymnasium.make``
    (scenario fields, ``flat_observation``, ...) over ``kwargs``. An unknown id raises
    ``ValueError``; without Ray, ``ImportError`` says what to install."""
    known = {"confmerge/RampMerge-v0"} | {s["gym_id"] for s in scenarios()}
    if gym_id not in known:
        raise ValueError(f"unknown confmerge env id {gym_id!r} (known: {', '.join(sorted(known))})")
    try:
        from ray.tune.registry import register_env
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("confmerge.rllib needs Ray: pip install 'confmerge[ray]' (or 'ray[rllib]')") from e
    register_env(name or gym_id, _creator(gym_id, kwargs))
    return name or gym_id


def _creator(gym_id: str, kwargs: dict[str, Any]) -> Callable[[Any], gymnasium.Env]:
    def create(env_config: Any) -> gymnasium.Env:
        return gymnasium.make(gym_id, **{**kwargs, **dict(env_config or {})})

    return create
