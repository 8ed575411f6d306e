"""``confmerge.evaluate``, ``summary`` and ``compare``: a user's agent on the reference's seeds,
measured by the harness's own code, compared by the functions that write ``results/``."""

from __future__ import annotations

import csv
import math
import pathlib

import gymnasium
import numpy as np
import pytest

import confmerge

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "results"

#: Columns measured from the world (the same for any driver of the same commands).
WORLD_COLUMNS = [
    "seed", "merged", "merge_time", "candidate", "min_headway", "violation", "collision",
    "failed_merge", "truncated", "min_ttc", "energy", "hdvs_behind", "at_fault_collision",
    "follower_min_accel", "follower_hard_brake", "max_abs_jerk", "comfortable", "merge_score",
]


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind == "f":
        return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))
    return a.shape == b.shape and bool(np.all(a == b))


def accelerate_then_merge(obs):
    """A crude agent from the observation alone: full throttle, ask to merge once fast."""
    speed = float(obs[0][1])
    return np.array([0.6, 1.0 if speed > 20.0 else -1.0])


def batched_agent(obs):
    return np.stack([accelerate_then_merge(o) for o in obs])


batched_agent.batched = True  # type: ignore[attr-defined]


def test_table_has_sweeps_columns_and_seeds():
    table = confmerge.evaluate(accelerate_then_merge, seeds=12, name="throttle")
    ref = confmerge.sweep(["naive"], [0.1], seeds=12)
    assert list(table) == list(ref)
    assert table["seed"].tolist() == [confmerge.SWEEP_SEED_BASE + i for i in range(12)]
    assert set(table["policy"]) == {"throttle"}
    assert np.all(np.isnan(table["eps"]))


def test_agent_kinds_and_batch_sizes_give_the_same_rows():
    single = confmerge.evaluate(accelerate_then_merge, seeds=15, name="a")
    for kwargs in ({"num_envs": 1}, {"num_envs": 4}, {"num_envs": 64}):
        batched = confmerge.evaluate(batched_agent, seeds=15, name="a", **kwargs)
        assert all(same(single[k], batched[k]) for k in single), kwargs

    class SB3Like:
        def predict(self, obs, deterministic=True):
            assert deterministic
            return batched_agent(obs), None

    sb3 = confmerge.evaluate(SB3Like(), seeds=15, name="a", num_envs=3)
    assert all(same(single[k], sb3[k]) for k in single)


def test_rows_are_what_a_gymnasium_loop_sees():
    """The row of each episode against the env's own info when the same agent drives it."""
    table = confmerge.evaluate(accelerate_then_merge, seeds=10, name="a")
    env = gymnasium.make("confmerge/RampMerge-v0")
    for i, seed in enumerate(table["seed"].tolist()):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(accelerate_then_merge(obs))
            done = terminated or truncated
        assert table["merged"][i] == info["merged"]
        assert table["collision"][i] == info["collision"]
        assert table["failed_merge"][i] == info["failed_merge"]
        assert table["truncated"][i] == truncated
        if info["merged"]:
            assert table["merge_time"][i] == info["merge_time"]
            assert table["candidate"][i] == info["merge_candidate"]
        if info["settled"]:
            assert table["min_headway"][i] == info["min_headway"]
            assert table["violation"][i] == info["violation"]


class WrappedPlanner:
    """A user's agent of the coordinator's view: it drives through the reference planner."""

    name = "my-planner"

    def __init__(self) -> None:
        self.policy = confmerge.make_policy("conformal", eps=0.1)

    def reset(self, env):
        self.policy.reset(env)

    def act(self, env):
        return self.policy.act(env)


def test_agent_around_the_reference_planner_gives_the_sweeps_rows():
    seeds = 25
    table = confmerge.evaluate(WrappedPlanner(), seeds=seeds, eps=0.1)
    ref = confmerge.sweep(["conformal"], [0.1], seeds=seeds)
    for column in WORLD_COLUMNS + ["eps", "missed_candidates", "shield_interventions"]:
        assert same(table[column], ref[column]), column
    # What the planner reports of itself stays with the planner: the agent reports nothing.
    assert np.all(table["infeasible_steps"] == 0) and np.all(table["decision_predictions"] == 0)
    assert set(table["policy"]) == {"my-planner"}


def test_shield_keeps_an_unsafe_agent_safe():
    def reckless(obs):
        return np.array([1.0, 1.0])

    plain = confmerge.evaluate(reckless, seeds=40, name="reckless")
    shielded = confmerge.evaluate(reckless, seeds=40, name="reckless-shielded", shield="conformal", eps=0.1)
    assert plain["violation"].sum() + plain["collision"].sum() > 0
    assert shielded["violation"].sum() + shielded["collision"].sum() < plain["violation"].sum() + plain["collision"].sum()
    assert shielded["shield_interventions"].sum() > 0
    assert np.all(shielded["eps"] == 0.1)


def test_agent_failures_name_the_seed_and_step():
    def breaks_at_step_3(obs):
        breaks_at_step_3.calls += 1
        if breaks_at_step_3.calls == 4:
            raise KeyError("boom")
        return np.zeros(2)

    breaks_at_step_3.calls = 0
    with pytest.raises(confmerge.AgentError, match=r"KeyError.*seed 10000000, step 3") as info:
        confmerge.evaluate(breaks_at_step_3, seeds=3, name="x", num_envs=1)
    assert isinstance(info.value.__cause__, KeyError)
    with pytest.raises(ValueError, match=r"seed 10000000, step 0: action component 0 is not a finite"):
        confmerge.evaluate(lambda obs: np.array([np.nan, 0.0]), seeds=2, name="x")
    with pytest.raises(ValueError, match=r"shape \(3,\) at episode seed 10000000, step 0"):
        confmerge.evaluate(lambda obs: np.zeros(3), seeds=2, name="x")
    with pytest.raises(ValueError, match=r"shape"):
        confmerge.evaluate(lambda obs: np.zeros((2, 2)), seeds=2, name="x", batched=True)
    with pytest.raises(ValueError, match=r"seed 10000000, step 0: action component 1 = 3 lies outside"):
        confmerge.evaluate(lambda obs: np.array([0.0, 3.0]), seeds=2, name="x", clip_actions=False)
    with pytest.raises(ValueError, match=r"not numbers"):
        confmerge.evaluate(lambda obs: "left", seeds=1, name="x")
    # Clipping on (the default): an action outside the space is its clipped value.
    wide = confmerge.evaluate(lambda obs: np.array([7.0, 3.0]), seeds=4, name="x")
    clipped = confmerge.evaluate(lambda obs: np.array([1.0, 1.0]), seeds=4, name="x")
    assert all(same(wide[k], clipped[k]) for k in wide)


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"name": "../escape"}, ValueError),
        ({"name": ""}, ValueError),
        ({"seeds": -1}, ValueError),
        ({"seeds": True}, TypeError),
        ({"seeds": "12"}, TypeError),
        ({"seeds": [1.5]}, TypeError),
        ({"seeds": [2**64]}, ValueError),
        ({"num_envs": 0}, ValueError),
        ({"num_envs": 2.5}, TypeError),
        ({"shield": "nonsense"}, ValueError),
        ({"shield": "conformal", "eps": 1.5}, ValueError),
        ({"executor": "spark"}, ValueError),
        ({"observation": "pixels"}, ValueError),
    ],
)
def test_bad_arguments_are_refused_before_any_episode(kwargs, error):
    calls = []

    def agent(obs):
        calls.append(1)
        return np.zeros(2)

    with pytest.raises(error):
        confmerge.evaluate(agent, **{"seeds": 3, "name": "x", **kwargs})
    assert not calls


def test_not_an_agent():
    with pytest.raises(TypeError, match="an agent is"):
        confmerge.evaluate(42, seeds=1)


def test_cache_resumes_and_refuses_damage(tmp_path):
    calls = []

    def agent(obs):
        calls.append(1)
        return np.array([0.4, 1.0 if obs[0][1] > 18 else -1.0])

    first = confmerge.evaluate(agent, seeds=9, name="cached", cache_dir=str(tmp_path), chunk_size=4)
    ran = len(calls)
    again = confmerge.evaluate(agent, seeds=9, name="cached", cache_dir=str(tmp_path), chunk_size=4)
    assert len(calls) == ran  # every chunk from the cache
    assert all(same(first[k], again[k]) for k in first)
    # An edited chunk fails its checksum and is run again, to the same rows.
    chunk = sorted(tmp_path.rglob("cached_s10000004_n4.csv"))[0]
    chunk.write_text(chunk.read_text().replace("true", "false", 1))
    third = confmerge.evaluate(agent, seeds=9, name="cached", cache_dir=str(tmp_path), chunk_size=4)
    assert len(calls) > ran
    assert all(same(first[k], third[k]) for k in first)
    # Another setup (a shield) is keyed apart: nothing of the unshielded rows is reused.
    before = len(calls)
    confmerge.evaluate(agent, seeds=4, name="cached", shield="conformal", cache_dir=str(tmp_path), chunk_size=4)
    assert len(calls) > before


def read_csv(path: pathlib.Path) -> dict[str, list[str]]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return {k: [r[k] for r in rows] for k in rows[0]}


def as_float(text: str) -> float:
    return math.nan if text == "" else float(text)


def test_summary_and_compare_are_the_results_tables():
    """summary() of results/episodes.csv is results/summary.csv; compare() against naive is
    results/paired.csv: the same Rust functions."""
    episodes = read_csv(RESULTS / "episodes.csv")
    got = confmerge.summary(episodes)
    want = read_csv(RESULTS / "summary.csv")
    assert list(got["policy"]) == want["policy"]
    for column, values in want.items():
        if column == "policy":
            continue
        assert same(np.asarray(got[column], dtype=np.float64), np.array([as_float(v) for v in values])), column

    naive = {k: [v for v, p in zip(col, episodes["policy"]) if p == "naive"] for k, col in episodes.items()}
    others = {k: [v for v, p in zip(col, episodes["policy"]) if p != "naive"] for k, col in episodes.items()}
    paired = confmerge.compare(others, reference=naive)
    want = read_csv(RESULTS / "paired.csv")
    rows = [i for i, r in enumerate(want["reference"]) if r == "naive"]
    assert list(paired["policy"]) == [want["policy"][i] for i in rows]
    for column in ("seeds", "both_merged", "merge_time_diff", "violation_diff_lo", "violation_diff_hi", "mcnemar_p"):
        assert same(np.asarray(paired[column], dtype=np.float64), np.array([as_float(want[column][i]) for i in rows])), column


def test_compare_runs_the_baseline_on_the_tables_seeds():
    table = confmerge.evaluate(accelerate_then_merge, seeds=30, name="throttle")
    paired = confmerge.compare(table, baseline="naive")
    assert list(paired["policy"]) == ["throttle"] and list(paired["reference"]) == ["naive"]
    assert paired["seeds"].tolist() == [30]
    text = confmerge.compare(table, baseline="naive", format="markdown")
    assert "| throttle |" in text and "| naive |" in text and "McNemar" in text
    with pytest.raises(ValueError, match="format"):
        confmerge.summary(table, format="xml")
    with pytest.raises(ValueError, match="one policy at one eps"):
        confmerge.compare(table, reference=confmerge.sweep(["naive", "oracle"], [0.1], seeds=3))


def test_a_learning_shield_runs_its_episodes_in_order_whatever_the_batch():
    agent = lambda obs: np.array([1.0, 1.0])  # noqa: E731
    one = confmerge.evaluate(agent, seeds=6, name="a", shield="adaptive", num_envs=1, chunk_size=2)
    many = confmerge.evaluate(agent, seeds=6, name="a", shield="adaptive", num_envs=8, chunk_size=3)
    assert all(same(one[k], many[k]) for k in one)
    with pytest.raises(ValueError, match="learns across episodes"):
        confmerge.evaluate(agent, seeds=2, name="a", shield="adaptive", executor="ray")


def test_the_cache_of_an_unshielded_agent_needs_no_model(tmp_path):
    agent = lambda obs: np.array([0.5, 1.0])  # noqa: E731
    first = confmerge.evaluate(agent, "dense", seeds=4, name="a", cache_dir=str(tmp_path))
    again = confmerge.evaluate(lambda obs: 1 / 0, "dense", seeds=4, name="a", cache_dir=str(tmp_path))
    assert all(same(first[k], again[k]) for k in first)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"name": "2024"}, "not a number"),
        ({"predictor": "constant-velocity"}, "give shield= too"),
    ],
)
def test_more_refusals(kwargs, match):
    with pytest.raises(ValueError, match=match):
        confmerge.evaluate(lambda obs: np.zeros(2), seeds=1, **{"name": "x", **kwargs})


def test_a_stable_baselines3_agent_evaluates_as_its_own_loop_sees_it():
    # The real thing where it is installed (not in CI: it needs torch; examples/agents.py
    # trains and evaluates PPO on 1000 seeds). A briefly trained PPO evaluated batched over
    # the vector env gives the rows its own one-episode-at-a-time Gymnasium loop sees.
    sb3 = pytest.importorskip("stable_baselines3")
    options = {"observation": "kinematics", "flat_observation": True}
    env = gymnasium.make("confmerge/RampMerge-v0", **options)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    table = confmerge.evaluate(model, seeds=6, name="ppo", num_envs=4, **options)
    for i, seed in enumerate(table["seed"]):
        obs, info = env.reset(seed=int(seed))
        while True:
            action, _ = model.predict(obs[None], deterministic=True)
            obs, _, terminated, truncated, info = env.step(action[0])
            if terminated or truncated:
                break
        assert bool(table["merged"][i]) == info["merged"] and bool(table["collision"][i]) == info["collision"], seed
        assert bool(table["violation"][i]) == info["violation"], seed
