"""Agent steps per second of ``confmerge.evaluate`` (a benchmark, not a test): a batched numpy
agent and a per-observation Python callable on the same seeds, median of ``--repeats`` runs.

    python bench/python/agent_speed.py [--seeds 300] [--repeats 5] [--num-envs 64]

Targets (issue #27): batched >= 200,000 agent steps/s, per-observation >= 50,000 on 2 cores.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

import confmerge


def batched(obs: np.ndarray) -> np.ndarray:
    # Accelerate, and ask to merge once the CAV is fast: a vectorised rule over the batch.
    out = np.empty((obs.shape[0], 2))
    out[:, 0] = 0.6
    out[:, 1] = np.where(obs[:, 0, 1] > 20.0, 1.0, -1.0)
    return out


batched.batched = True  # type: ignore[attr-defined]

_MERGE = np.array([0.6, 1.0])
_WAIT = np.array([0.6, -1.0])


def single(obs: np.ndarray) -> np.ndarray:
    return _MERGE if obs[0, 1] > 20.0 else _WAIT


def measure(agent, seeds: int, num_envs: int) -> float:
    start = time.perf_counter()
    confmerge.evaluate(agent, seeds=seeds, name="speed", num_envs=num_envs, progress=False)
    return time.perf_counter() - start


def cpu() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--num-envs", type=int, default=64)
    args = parser.parse_args()
    print(f"CPU: {cpu()}")
    for label, agent, target in (("batched numpy agent", batched, 200_000), ("per-observation callable", single, 50_000)):
        rates = []
        for _ in range(args.repeats):
            elapsed = measure(agent, args.seeds, args.num_envs)
            rates.append(count_steps(agent, args.seeds) / elapsed)
        median = statistics.median(rates)
        print(f"{label}: median {median:,.0f} agent steps/s over {args.repeats} runs of {args.seeds} episodes ({median / target:.2f}x the target of {target:,})")


_STEPS: dict[int, int] = {}


def count_steps(agent, seeds: int) -> int:
    """Agent steps of the run: every action asked for (counted once by a counting agent)."""
    if seeds not in _STEPS:
        calls = [0]

        def counting(obs):
            calls[0] += obs.shape[0]
            return batched(obs)

        counting.batched = True  # type: ignore[attr-defined]
        confmerge.evaluate(counting, seeds=seeds, name="count", progress=False)
        _STEPS[seeds] = calls[0]
    return _STEPS[seeds]


if __name__ == "__main__":
    main()
