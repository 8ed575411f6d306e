"""The Gymnasium environments: ``RampMergeEnv`` (one merge) and ``RampMergeVecEnv`` (a batch
stepped in Rust), thin faces of the Rust ``MergeEnv`` and ``VecMergeEnv``."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _checks, _confmerge
from ._binding import _config_json, default_config

if TYPE_CHECKING:  # annotations only: policies drive envs, envs never build policies
    from .policy import Policy

def _spaces(env: Any, flat: bool) -> tuple[spaces.Box, spaces.Box]:
    # float32 both (what Stable-Baselines3's checker asks for); the env takes any float action
    # and computes in float64, and a Policy's actions are float64 so that they are exact.
    rows, feats = env.observation_shape
    bound = env.observation_bound
    obs = spaces.Box(-bound, bound, shape=(rows * feats,) if flat else (rows, feats), dtype=np.float32)
    act = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return obs, act


#: The environment's own options (not scenario fields) and their defaults.
ENV_OPTIONS: dict[str, Any] = {
    "observation": "raw",
    "flat_observation": False,
    "clip_actions": True,
    "render_width": 960,
    "render_height": 320,
    "render_span": 100.0,
    "render_modes": False,
}


def _check_options(options: dict[str, Any]) -> dict[str, Any]:
    """The env's options (``ENV_OPTIONS``) checked, each by its kind: before any is used, so a
    bad one is refused where it is given (``configure`` included), not at a later reset."""
    out = dict(options)
    for key, value in options.items():
        if key in ("flat_observation", "clip_actions", "render_modes"):
            out[key] = _checks.flag(key, value)
        elif key in ("render_width", "render_height"):
            out[key] = _checks.count(key, value, 1, _confmerge.MAX_RENDER_SIDE)
        elif key == "render_span":
            out[key] = _checks.number(key, value, positive=True)
        elif key == "observation" and not isinstance(value, str):
            raise TypeError(f"observation must be a str, got {type(value).__name__} {value!r}")
    return out


class RampMergeEnv(gymnasium.Env):
    # The docstring is the Rust environment's documentation (one source: env/src/ramp_merge.md),
    # set below the class.

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, scenario: str | None = None, **config: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        #: A ``Policy`` whose plan ``render()`` draws (the plan of the step just taken), or None.
        self.render_policy: Policy | None = None
        self._scenario = scenario
        self._options = dict(ENV_OPTIONS)
        self._config: dict[str, Any] = {}
        self._pending: dict[str, Any] = {}
        self._apply(config)

    @classmethod
    def _around(cls, env: Any, setup: dict[str, Any]) -> "RampMergeEnv":
        # A RampMergeEnv on an existing Rust env (an evaluation's slot, `confmerge.evaluate`),
        # built with the scenario, fields and options of `setup`.
        self = cls.__new__(cls)
        self.render_mode, self.render_policy = None, None
        self._scenario, self._options, self._config, self._pending = setup["scenario"], dict(ENV_OPTIONS), {}, {}
        options = {k: setup[k] for k in ("observation", "flat_observation", "clip_actions")}
        self._apply({**setup["config"], **options}, env)
        return self

    def _apply(self, changes: dict[str, Any], built: Any = None) -> None:
        # Scenario fields go to Rust (validated there); the env's options are checked here.
        options = _check_options({k: v for k, v in changes.items() if k in ENV_OPTIONS})
        fields = {k: v for k, v in changes.items() if k not in ENV_OPTIONS and k != "scenario"}
        scenario = changes.get("scenario", self._scenario)
        merged_options = {**self._options, **options}
        merged_fields = {**self._config, **fields}
        env = built or _confmerge.Env(
            _config_json(merged_fields, scenario), str(merged_options["observation"]), bool(merged_options["clip_actions"])
        )
        self._scenario, self._options, self._config, self._env = scenario, merged_options, merged_fields, env
        self._flat = bool(merged_options["flat_observation"])
        self._render = (
            int(merged_options["render_width"]),
            int(merged_options["render_height"]),
            float(merged_options["render_span"]),
            bool(merged_options["render_modes"]),
        )
        self.observation_space, self.action_space = _spaces(self._env, self._flat)

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """The default configuration (highway-env's convention): every field of the ``paper``
        scenario, ``scenario``, and the env's options (``ENV_OPTIONS``)."""
        return {**default_config(), "scenario": None, **ENV_OPTIONS}

    @property
    def config(self) -> dict[str, Any]:
        """The whole configuration in use: every scenario field, ``scenario`` and the options."""
        return {**json.loads(_config_json(self._config, self._scenario)), "scenario": self._scenario, **self._options}

    def configure(self, config: dict[str, Any]) -> None:
        """Changes the configuration from the next ``reset`` on (highway-env's way); keys are
        those of ``config``. An unknown key or a bad value raises ``ValueError`` here, not at
        the reset."""
        config = _checks.mapping("config", config)
        unknown = set(config) - set(self.default_config())
        if unknown:
            raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")
        _check_options({k: v for k, v in config.items() if k in ENV_OPTIONS})
        pending = {**self._pending, **config}
        # Validate now (builds a throwaway env with the pending changes).
        fields = {k: v for k, v in pending.items() if k not in ENV_OPTIONS and k != "scenario"}
        options = {**self._options, **{k: v for k, v in pending.items() if k in ENV_OPTIONS}}
        _confmerge.Env(_config_json({**self._config, **fields}, pending.get("scenario", self._scenario)), str(options["observation"]), bool(options["clip_actions"]))
        self._pending = pending

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return obs.reshape(-1) if self._flat else obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = _checks.optional_seed("seed", seed)
        options = _checks.mapping("options", options)
        super().reset(seed=seed)
        changes = {**self._pending, **_checks.mapping('options["config"]', options.get("config"))}
        if changes:
            self._apply(changes)
            self._pending = {}
        # The seed scheme: reset(seed=s) runs episode seed s itself (the episode of
        # `confmerge simulate --seed s` and of the sweep row with seed s); reset() without a seed
        # draws the next episode seed from np_random (seeded by the last reset(seed=...)).
        episode_seed = seed if seed is not None else int(self.np_random.integers(0, 2**63 - 1))
        obs, info = self._env.reset(episode_seed)
        return self._obs(obs), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        obs, reward, terminated, truncated, info = self._env.step(np.ascontiguousarray(a))
        return self._obs(obs), reward, terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            policy = None if self.render_policy is None else self.render_policy._inner
            return self._env.render(*self._render, policy)
        return None

    def close(self) -> None:
        pass


RampMergeEnv.__doc__ = (
    _confmerge.ENV_DOC
    + """
## Python
Keyword arguments of ``RampMergeEnv(...)`` / ``gymnasium.make(...)`` are scenario config fields
(``default_config()`` lists them) and the env's options (``ENV_OPTIONS``: ``observation``,
``flat_observation``, ``clip_actions``, ``render_width``, ``render_height``, ``render_span``,
``render_modes``); ``configure({...})`` or ``reset(options={"config": {...}})`` changes them.
``flat_observation=True`` gives the observation as one vector of ``rows x features`` (row-major),
for learners that take flat inputs. ``render_mode="rgb_array"``: ``render()`` returns a ``(render_height, render_width, 3)`` uint8
frame (default 960x320) of ``render_span`` metres of road (default 100) around the CAV, to
scale: lanes and markings, the ramp's approach, merging section and taper, the candidates, cars
coloured by role (HDVs by hidden mode with ``render_modes=True``, a privileged view), and a
panel with time, CAV speed and plan. Set ``env.unwrapped.render_policy = policy`` to draw that
policy's plan of the step just taken: its candidate, the planned slot, and each neighbour's
bound as a shaded band (the positions from which the neighbour, at its current speed, would
reach the candidate inside its bound). ``confmerge.record_video`` writes a whole episode as a GIF.
"""
)


class RampMergeVecEnv(VectorEnv):
    """``num_envs`` merge environments stepped together in Rust (rayon, GIL released).

    ``autoreset_mode``: ``AutoresetMode.NEXT_STEP`` (the default, as ``gymnasium.make_vec``'s) or
    ``AutoresetMode.SAME_STEP`` (an ended episode is reset in the step that ends it, its last
    observation and info in ``info["final_obs"]`` and ``info["final_info"]`` with their masks, as
    Stable-Baselines3 and CleanRL expect); step for step the same as a ``SyncVectorEnv`` of
    ``RampMergeEnv`` in that mode."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = None,
        scenario: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        observation: str = "raw",
        flat_observation: bool = False,
        clip_actions: bool = True,
        **config: Any,
    ) -> None:
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self._same_step = mode == AutoresetMode.SAME_STEP
        self._upcoming: list[int] | None = None
        # The time limit is the scenario's `time_limit`; `max_episode_steps` (passed by
        # gymnasium.make_vec from the registration) must agree with it.
        self.num_envs = _checks.count("num_envs", num_envs, 1, _confmerge.MAX_VEC_ENVS)
        flat_observation = _checks.flag("flat_observation", flat_observation)
        clip_actions = _checks.flag("clip_actions", clip_actions)
        if not isinstance(observation, str):
            raise TypeError(f"observation must be a str, got {type(observation).__name__} {observation!r}")
        # Render options mean nothing to a vector env without rendering; the others are fields.
        self._config = {k: v for k, v in config.items() if not k.startswith("render_")}
        config_json = _config_json(self._config, scenario)
        self._vec = _confmerge.VecEnv(config_json, self.num_envs, self._same_step, str(observation), bool(clip_actions))
        single = _confmerge.Env(config_json, str(observation), bool(clip_actions))
        if max_episode_steps is not None and max_episode_steps < single.max_steps:
            raise ValueError(f"max_episode_steps={max_episode_steps} is below the scenario's time limit of {single.max_steps} steps")
        self._flat = bool(flat_observation)
        self.single_observation_space, self.single_action_space = _spaces(single, self._flat)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        _checks.mapping("options", options)
        if seed is None:
            seeds = [int(s) for s in np.random.SeedSequence().generate_state(self.num_envs, dtype=np.uint64) % (2**63)]
        elif np.ndim(seed) == 0:  # one seed (a number, or a numpy scalar or 0-d array): the first
            first = _checks.seed("seed", seed.item() if isinstance(seed, np.ndarray) else seed)
            _checks.seed("seed + num_envs - 1", first + self.num_envs - 1)
            seeds = [first + i for i in range(self.num_envs)]
        else:
            seeds = _checks.seeds("seed", seed, 0)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must hold one seed per env ({self.num_envs}), got {len(seeds)}")
        # Env i runs episode seed seeds[i], as a single RampMergeEnv reset with seed=seeds[i] does;
        # later episodes draw their seeds from the env's own generator, seeded with seeds[i].
        # Each env keeps its own generator, exactly as gymnasium.Env.np_random would, so autoreset
        # episodes match a SyncVectorEnv of RampMergeEnv step for step.
        self._rngs = [gymnasium.utils.seeding.np_random(s)[0] for s in seeds]
        obs = self._obs(self._vec.reset(seeds))
        # SAME_STEP: the seed each env resets with if its episode ends, drawn ahead (each env's
        # generator advances once per reset, as a single env's would).
        self._upcoming = [self._next_seed(i) for i in range(self.num_envs)] if self._same_step else None
        return obs, self._info()

    def step(self, actions):
        a = np.ascontiguousarray(np.asarray(actions, dtype=np.float64))
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), one action per env, got {a.shape}")
        if self._same_step:
            if self._upcoming is None:
                raise RuntimeError("step() called before reset(); call reset() first")
            obs, rewards, terminated, truncated = self._vec.step(a, self._upcoming)
            info = self._info()
            for i, final in enumerate(self._vec.final_steps()):
                if final is not None:
                    last = final[0].reshape(-1) if self._flat else final[0]
                    info = self._add_info(info, {"final_obs": last, "final_info": final[1]}, i)
                    self._upcoming[i] = self._next_seed(i)
            return self._obs(obs), rewards, terminated, truncated, info
        pending = self._vec.pending_resets()
        seeds = [self._next_seed(i) if p else 0 for i, p in enumerate(pending)] if any(pending) else None
        obs, rewards, terminated, truncated = self._vec.step(a, seeds)
        return self._obs(obs), rewards, terminated, truncated, self._info()

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return obs.reshape(self.num_envs, -1) if self._flat else obs

    def _next_seed(self, i: int) -> int:
        return int(self._rngs[i].integers(0, 2**63 - 1))

    def _info(self) -> dict[str, Any]:
        info = self._vec.info()
        defined = {"merge_time": info["merged"], "merge_candidate": info["merged"], "min_headway": info["settled"]}
        for key in list(info):
            info["_" + key] = defined.get(key, np.ones(self.num_envs, dtype=bool)).copy()
        # A nested dict carries its own masks, as Gymnasium's vector info does.
        rewards = info["rewards"]
        for key in list(rewards):
            rewards["_" + key] = np.ones(self.num_envs, dtype=bool)
        return info

    def close_extras(self, **kwargs: Any) -> None:
        pass


def _rust_env(env: gymnasium.Env) -> Any:
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, RampMergeEnv):
        raise TypeError(f"a confmerge policy drives a RampMergeEnv, got {type(base).__name__}")
    return base._env
