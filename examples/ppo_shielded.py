"""PPO (Stable-Baselines3) on the merge env, without and with the conformal safety shield.

Not part of CI (it needs torch). Install and run, from a checkout:

    python3 -m venv .venv && .venv/bin/pip install . stable-baselines3
    .venv/bin/python examples/ppo_shielded.py --steps 100000

Trains one PPO agent per setting on the flat observation, then evaluates each on the sweep's
first `--episodes` seeds (the same episodes for both, as in `confmerge sweep`) and prints
success, eq. (5) violations, collisions, merge time and how often the shield acted.
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import confmerge
from confmerge.wrappers import SafetyShield


def make(shielded: bool) -> gymnasium.Env:
    env = gymnasium.make("confmerge/RampMerge-v0", flat_observation=True)
    return SafetyShield(env, bound="conformal", eps=0.1) if shielded else env


def evaluate(model, shielded: bool, episodes: int) -> dict[str, float]:
    env = make(shielded)
    rows = []
    for i in range(episodes):
        obs, info = env.reset(seed=confmerge.SWEEP_SEED_BASE + i)
        acted = 0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            acted += bool(info.get("shield_acted", False))
            if terminated or truncated:
                break
        rows.append((info["merged"] and not info["collision"], info["violation"], info["collision"], info.get("merge_time", np.nan), acted))
    a = np.array(rows, dtype=float)
    merged = a[:, 0] > 0
    return {
        "success": a[:, 0].mean(),
        "violation": a[:, 1].mean(),
        "collision": a[:, 2].mean(),
        "merge time s (successful)": float(np.nanmean(a[merged, 3])) if merged.any() else float("nan"),
        "shield acted, steps per episode": a[:, 4].mean(),
    }


def main() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="training steps per agent")
    parser.add_argument("--episodes", type=int, default=200, help="evaluation episodes per agent")
    parser.add_argument("--seed", type=int, default=0, help="PPO's seed")
    args = parser.parse_args()
    check_env(make(False).unwrapped)  # Stable-Baselines3's own checker
    for shielded in (False, True):
        env = make(shielded)
        model = PPO("MlpPolicy", env, seed=args.seed, verbose=0)
        model.learn(total_timesteps=args.steps)
        print("shielded" if shielded else "plain   ", evaluate(model, shielded, args.episodes), flush=True)


if __name__ == "__main__":
    main()
