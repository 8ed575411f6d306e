"""confmerge: safe merging in mixed traffic with confidence.

``import confmerge`` registers the Gymnasium ids ``confmerge/RampMerge-v0`` (and its vector
entry point, so ``gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=N)`` is batched in Rust).
"""

from __future__ import annotations

import gymnasium

from . import _confmerge
from ._binding import POLICIES, SWEEP_SEED_BASE, default_config, policies, scenarios
from .envs import ENV_OPTIONS, RampMergeEnv, RampMergeVecEnv
from .evaluation import AgentError, compare, evaluate, summary
from .policy import Policy, make_policy, record_video
from .predictors import Calibration, Predictor, ReferenceStream, calibrate, conformal_bound, open_loop_coverage
from .sweeps import sweep

#: The package's version, the crates' (one version for both; ``confmerge --version`` prints it).
__version__: str = _confmerge.__version__

__all__ = [
    "ENV_OPTIONS",
    "POLICIES",
    "SWEEP_SEED_BASE",
    "AgentError",
    "Calibration",
    "Policy",
    "Predictor",
    "ReferenceStream",
    "RampMergeEnv",
    "RampMergeVecEnv",
    "calibrate",
    "compare",
    "conformal_bound",
    "default_config",
    "evaluate",
    "make_policy",
    "open_loop_coverage",
    "policies",
    "record_video",
    "scenarios",
    "summary",
    "sweep",
    "wrappers",
]

gymnasium.register(
    id="confmerge/RampMerge-v0",
    entry_point="confmerge:RampMergeEnv",
    vector_entry_point="confmerge:RampMergeVecEnv",
)
# No max_episode_steps: the env truncates itself at its scenario's `time_limit`, so
# `make(..., time_limit=100)` runs 100 s (a TimeLimit wrapper of 600 steps cut it at 60 s).
# One id per named scenario: confmerge/RampMerge-Paper-v0 (the same as RampMerge-v0), -Peak-, ...
for _name, _gym, _text, _sources in _confmerge.scenarios():
    gymnasium.register(
        id=f"confmerge/RampMerge-{_gym}-v0",
        entry_point="confmerge:RampMergeEnv",
        vector_entry_point="confmerge:RampMergeVecEnv",
        kwargs={"scenario": _name},
    )


from . import wrappers  # noqa: E402  (registered envs first)
