"""Learned agents on the board: PPO, plain and behind the conformal shield, beside the registry.

Not part of CI or of command 1 (it needs torch). From a checkout:

    python3 -m venv .venv && .venv/bin/pip install . stable-baselines3
    .venv/bin/python examples/agents.py --out results

Trains Stable-Baselines3's PPO twice with fixed seeds (``--seed``, torch on one thread), on
``confmerge/RampMerge-v0`` with highway-env's normalised observation, once alone and once
behind ``SafetyShield(bound="conformal", eps=0.1)``; saves both (``--models``, SB3 zips); runs
``confmerge.evaluate`` on the sweep's first ``--seeds`` episode seeds (10000000 + i, those of
``results/episodes.csv``; training draws its episode seeds from the env's ``np_random`` in
[0, 2^63), so it meets a test seed with probability below 1e-9) beside conformal, naive,
gap-acceptance, greedy, random and oracle from ``confmerge.sweep`` on the same seeds; and writes
``OUT/agents.md``: every row with its intervals, the paired comparisons against conformal and
of the shielded agent against the plain one, the merge scores, and how each agent's episodes
end. ``--evaluate-only`` evaluates agents saved before. ``--trace SEED`` prints one episode of
the saved plain agent step by step beside the planner's (where the difference comes from).

torch's arithmetic is not promised bit-identical across machines and versions: the agents (and
so their rows) are reproducible on one machine and install, the reference rows everywhere.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import time

import gymnasium
import numpy as np

import confmerge
from confmerge.wrappers import SafetyShield

#: The env options the agents are trained and evaluated with.
OPTIONS = {"observation": "kinematics", "flat_observation": True}
#: The shield's bound and miscoverage, in training and evaluation.
SHIELD = {"shield": "conformal", "eps": 0.1}
#: The registry's policies on the board (at eps 0.1 where they take one).
REFERENCE = ["conformal", "naive", "gap-acceptance", "greedy", "random", "oracle"]


def make_env(shielded: bool) -> gymnasium.Env:
    env = gymnasium.make("confmerge/RampMerge-v0", **OPTIONS)
    return SafetyShield(env, bound=SHIELD["shield"], eps=SHIELD["eps"]) if shielded else env


def train(shielded: bool, steps: int, seed: int, path: pathlib.Path) -> float:
    """Trains one agent and saves it at ``path``; returns the wall time in seconds."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    start = time.perf_counter()
    env = make_vec_env(lambda: make_env(shielded), n_envs=4, seed=seed)
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.zip")
    model.save(tmp)
    os.replace(tmp, path)
    return time.perf_counter() - start


def concat(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    keys = list(tables[0])
    return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in keys}


def rows_of(table: dict[str, np.ndarray], policy: str) -> dict[str, np.ndarray]:
    keep = np.asarray(table["policy"]) == policy
    return {k: np.asarray(v)[keep] for k, v in table.items()}


def endings(table: dict[str, np.ndarray]) -> str:
    """How each policy's episodes end, with the first seeds of each kind (to trace)."""
    out = [
        "| policy | merged safely | eq. (5) violated, no collision | collision (at fault) | passed every candidate | time limit | merges behind the whole platoon | merges at the first candidate | merge time s, p25 / p50 / p75 | first violating seeds | first colliding seeds |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for policy in dict.fromkeys(np.asarray(table["policy"]).tolist()):
        t = rows_of(table, policy)
        n = len(t["seed"])
        safe = t["merged"] & ~t["violation"] & ~t["collision"]
        first = lambda mask: ", ".join(str(s) for s in t["seed"][mask][:3]) or "-"  # noqa: E731
        merged = t["merged"]
        share = lambda mask: f"{mask[merged].mean():.3f}" if merged.any() else "-"  # noqa: E731
        times = " / ".join(f"{q:.1f}" for q in np.quantile(t["merge_time"][merged], [0.25, 0.5, 0.75])) if merged.any() else "-"
        out.append(
            f"| {policy} | {safe.sum()}/{n} | {(t['violation'] & ~t['collision']).sum()} | {t['collision'].sum()} ({t['at_fault_collision'].sum()}) "
            f"| {t['failed_merge'].sum()} | {t['truncated'].sum()} | {share(t['hdvs_behind'] == 0)} | {share(t['candidate'] == 0)} | {times} "
            f"| {first(t['violation'] & ~t['collision'])} | {first(t['collision'])} |"
        )
    return "\n".join(out) + "\n"


def trace(model_path: pathlib.Path, seed: int) -> None:
    """The plain agent's episode ``seed`` step by step, beside what the conformal planner would do
    in the same state (its action, read from the same env)."""
    from stable_baselines3 import PPO

    model = PPO.load(model_path, device="cpu")
    env = gymnasium.make("confmerge/RampMerge-v0", **OPTIONS)
    planner = confmerge.make_policy("conformal", eps=0.1)
    obs, _ = env.reset(seed=seed)
    planner.reset(env.unwrapped)
    print(f"seed {seed}: t s, agent [accel, merge], planner [accel, merge], then the CAV's x m and v m/s")
    while True:
        action, _ = model.predict(obs, deterministic=True)
        reference = planner.act(env.unwrapped)
        obs, _, terminated, truncated, info = env.step(action)
        print(f"{info['time']:6.1f}  {np.round(action, 2)}  {np.round(reference, 2)}  {info['cav_position']:8.1f} {info['cav_speed']:6.2f}")
        if terminated or truncated:
            print({k: info[k] for k in ("merged", "violation", "collision", "failed_merge")})
            return


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300_000, help="training steps per agent")
    parser.add_argument("--seeds", type=int, default=1000, help="evaluation episodes (the sweep's first seeds)")
    parser.add_argument("--seed", type=int, default=0, help="PPO's and the training envs' seed")
    parser.add_argument("--models", default="target/agents", help="where the trained agents are saved")
    parser.add_argument("--out", default="results", help="where agents.md is written")
    parser.add_argument("--evaluate-only", action="store_true", help="evaluate the agents saved in --models")
    parser.add_argument("--trace", type=int, default=None, metavar="SEED", help="print one episode of the plain agent")
    args = parser.parse_args()

    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)  # one thread: the same agent from the same seed on this machine
    models = pathlib.Path(args.models)
    agents = {"ppo": (False, models / "ppo.zip"), "ppo-shielded": (True, models / "ppo-shielded.zip")}
    if args.trace is not None:
        trace(agents["ppo"][1], args.trace)
        return
    trained = {}
    if not args.evaluate_only:
        for name, (shielded, path) in agents.items():
            trained[name] = train(shielded, args.steps, args.seed, path)
            print(f"{name}: trained {args.steps} steps in {trained[name]:.0f} s -> {path}", flush=True)

    tables = []
    for name, (shielded, path) in agents.items():
        model = PPO.load(path, device="cpu")
        tables.append(confmerge.evaluate(model, seeds=args.seeds, name=name, **OPTIONS, **(SHIELD if shielded else {})))
        print(f"{name}: evaluated on {args.seeds} seeds", flush=True)
    reference = confmerge.sweep(REFERENCE, [0.1], seeds=args.seeds)
    conformal = rows_of(reference, "conformal")
    others = [rows_of(reference, p) for p in REFERENCE[1:]]
    board = concat(tables + others)

    lines = [
        "# Learned agents on the board",
        "",
        "Written by `python examples/agents.py "
        + f"--steps {args.steps} --seeds {args.seeds} --seed {args.seed} --out {args.out}` "
        + ("(this file by `--evaluate-only` on the agents that command saved) " if args.evaluate_only else "")
        + f"(Stable-Baselines3 {__import__('stable_baselines3').__version__}, torch {torch.__version__} on the CPU, one thread; "
        + f"{platform.processor() or platform.machine()}). PPO (`MlpPolicy`, SB3's defaults, 4 envs) on "
        + "`confmerge/RampMerge-v0` with `observation=\"kinematics\", flat_observation=True`; `ppo-shielded` was trained "
        + "and is evaluated behind `SafetyShield(bound=\"conformal\", eps=0.1)`. Every row is `confmerge.evaluate` "
        + "or `confmerge.sweep` on the same episode seeds (the sweep's first "
        + f"{args.seeds}, 10000000 + i), measured by the same Rust code.",
        "",
        "## Every row, against conformal (eps 0.1)",
        "",
        confmerge.compare(board, baseline="conformal", reference=conformal, format="markdown"),
        "",
        "## What the shield does for PPO (paired, on the same seeds)",
        "",
        confmerge.compare(tables[1], baseline="ppo", reference=tables[0], format="markdown"),
        "",
        "## How the episodes end",
        "",
        endings(concat([conformal, *tables, *others])),
    ]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "agents.md.partial"
    tmp.write_text("\n".join(lines))
    os.replace(tmp, out / "agents.md")
    print(f"wrote {out / 'agents.md'}")


if __name__ == "__main__":
    main()
