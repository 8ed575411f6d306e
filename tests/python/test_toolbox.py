"""The toolbox from Python: policies and sweeps from the committed reference model."""

import pathlib

import gymnasium
import numpy as np
import pytest

import confmerge

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "results"


def _drive(env, policy):
    """Steps `env` with `policy` until the episode ends; returns the last info."""
    while True:
        _, _, term, trunc, info = env.step(policy.act(env))
        if term or trunc:
            return info


@pytest.mark.parametrize("name", ["conformal", "naive", "gaussian", "gap-acceptance"])
def test_policies_driven_from_python_merge_where_they_plan(name):
    env = confmerge.RampMergeEnv()
    policy = confmerge.make_policy(name, eps=0.1, model_dir=RESULTS)
    for seed in range(4):
        env.reset(seed=seed)
        policy.reset(env)
        for _ in range(600):
            action = policy.act(env)
            assert action.shape == (2,)
            _, _, term, trunc, info = env.step(action)
            if term or trunc:
                break
        assert term or trunc
        # The plan is executed through the [-1, 1] action encoding: the CAV merges.
        assert info["merged"] and not info["failed_merge"], (name, seed, info)
        assert not info["collision"]


@pytest.mark.parametrize("name", ["conformal", "naive", "one-sided", "joint", "monotone", "adaptive", "gap-acceptance", "headway", "oracle"])
def test_an_episode_driven_from_python_equals_the_rust_harness(name):
    # The harness's episode row (confmerge.sweep runs run_episode) against the same episode
    # driven from Python through actions: the same merge, to the rounding of the action encoding.
    # The seed scheme: sweep(seeds=3) runs episode seeds SWEEP_SEED_BASE + 0, 1, 2 (as the CLI and
    # results/episodes.csv), and env.reset(seed=s) replays the row with seed s.
    rows = confmerge.sweep([name], eps=[0.1], seeds=3, model_dir=RESULTS)
    seeds = [10_000_000, 10_000_001, 10_000_002]
    assert list(rows["seed"]) == seeds and confmerge.SWEEP_SEED_BASE == seeds[0]
    env = gymnasium.make("confmerge/RampMerge-v0")
    policy = confmerge.make_policy(name, eps=0.1, model_dir=RESULTS)
    for k, seed in enumerate(seeds):
        env.reset(seed=seed)
        policy.reset(env)
        info = _drive(env, policy)
        assert info["merged"] == rows["merged"][k], (name, seed)
        assert info["collision"] == rows["collision"][k] and info["failed_merge"] == rows["failed_merge"][k]
        if info["merged"]:
            assert info["merge_candidate"] == rows["candidate"][k]
            assert info["merge_time"] == pytest.approx(rows["merge_time"][k], abs=1e-9)
        if info["settled"]:
            assert info["min_headway"] == pytest.approx(rows["min_headway"][k], abs=1e-9)


def test_oracle_never_violates_from_python():
    env = confmerge.RampMergeEnv()
    policy = confmerge.make_policy("oracle", model_dir=RESULTS)
    for seed in range(5):
        env.reset(seed=seed)
        policy.reset(env)
        info = _drive(env, policy)
        assert info["merged"] and not info["violation"] and not info["collision"]


def test_sweep_returns_numpy_columns():
    table = confmerge.sweep(["conformal", "oracle"], eps=[0.1, 0.05], seeds=6, model_dir=RESULTS)
    assert len(table["policy"]) == 18
    assert table["merge_time"].dtype == np.float64 and table["violation"].dtype == np.bool_
    assert all(isinstance(c, np.ndarray) for c in table.values()), "one column type"
    assert table["policy"].dtype.kind == "U" and set(table["policy"]) == {"conformal", "oracle"}
    assert np.isnan(table["eps"][table["policy"] == "oracle"]).all()
    again = confmerge.sweep(("conformal", "oracle"), eps=np.array([0.1, 0.05]), seeds=6, model_dir=RESULTS)
    np.testing.assert_array_equal(table["min_headway"], again["min_headway"])


def test_registry_reaches_python_and_every_episode_field_is_a_column():
    names = [p["name"] for p in confmerge.policies()]
    assert tuple(names) == confmerge.POLICIES and "headway" in names
    gap = next(p for p in confmerge.policies() if p["name"] == "gap-acceptance")
    assert gap["params"]["margin"][0] == 0.5 and not gap["uses_eps"]
    policy = confmerge.make_policy("gap-acceptance", model_dir=RESULTS, params={"margin": 1.0})
    assert policy.name == "gap-acceptance"
    with pytest.raises(ValueError, match="no parameter"):
        confmerge.make_policy("gap-acceptance", model_dir=RESULTS, params={"gap": 1.0})
    table = confmerge.sweep(["naive"], eps=[0.1], seeds=3, model_dir=RESULTS)
    header = (RESULTS / "episodes.csv").read_text().splitlines()[0].split(",")
    assert list(table) == header, "one column per field of the Rust EpisodeRow, in its order"
    assert table["missed_candidates"].dtype == np.int64 and table["min_ttc"].dtype == np.float64


def test_a_model_knows_its_scenario():
    with pytest.raises(ValueError, match="was made for scenario paper"):
        confmerge.make_policy("conformal", model_dir=RESULTS, scenario="peak")
    policy = confmerge.make_policy("conformal", model_dir=RESULTS, scenario="peak", shift=True)
    assert policy.name == "conformal"
    with pytest.raises(ValueError, match="made for scenario"):
        confmerge.sweep(["naive"], eps=[0.1], seeds=2, model_dir=RESULTS, delta=1.5)


@pytest.mark.parametrize("name", ["conformal", "oracle"])
def test_a_policy_used_without_reset_starts_the_episode_itself(name):
    # Forgetting policy.reset(env) used to raise PanicException (state sized for no episode) or
    # replay a plan of the last episode; the policy now notices the new episode.
    env = confmerge.RampMergeEnv()
    policy = confmerge.make_policy(name, model_dir=RESULTS)
    for seed in (3, 4):
        env.reset(seed=seed)
        info = _drive(env, policy)
        reference = confmerge.make_policy(name, model_dir=RESULTS)
        env.reset(seed=seed)
        reference.reset(env)
        info2 = _drive(env, reference)
        assert info == info2, (name, seed)


def test_bad_toolbox_input_raises_the_expected_exceptions():
    with pytest.raises(ValueError, match="unknown policy"):
        confmerge.make_policy("telepathy", model_dir=RESULTS)
    with pytest.raises(ValueError, match="eps"):
        confmerge.make_policy("conformal", eps=1.5, model_dir=RESULTS)
    with pytest.raises(FileNotFoundError, match="confmerge reproduce --out /nonexistent"):
        confmerge.make_policy("conformal", model_dir="/nonexistent")
    with pytest.raises(ValueError, match="eps"):
        confmerge.sweep(["conformal"], eps=[0.0], seeds=2, model_dir=RESULTS)
    with pytest.raises(TypeError):
        confmerge.make_policy("naive", model_dir=RESULTS).act(object())


@pytest.mark.parametrize("name", ["conformal", "oracle", "gap-acceptance"])
def test_a_policy_refuses_an_env_of_another_scenario(name):
    # A model for 10 candidates read against an env with 5 would index past its buffers.
    policy = confmerge.make_policy(name, model_dir=RESULTS)
    env = gymnasium.make("confmerge/RampMerge-v0", num_candidates=5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="built for scenario"):
        policy.reset(env)
    with pytest.raises(ValueError, match="built for scenario"):
        policy.act(env)
    same = gymnasium.make("confmerge/RampMerge-v0")
    same.reset(seed=0)
    policy.reset(same)
    assert policy.act(same).shape == (2,)


def test_the_reference_model_ships_in_the_package(tmp_path, monkeypatch):
    # From a folder with no results/ in it, the default is the embedded reference: the same
    # episodes as the committed model and calibration give.
    monkeypatch.chdir(tmp_path)
    policy = confmerge.make_policy("conformal")
    env = gymnasium.make("confmerge/RampMerge-v0")
    env.reset(seed=1)
    policy.reset(env)
    assert policy.act(env).shape == (2,)
    embedded = confmerge.sweep(["conformal", "naive"], eps=[0.1], seeds=4)
    files = confmerge.sweep(["conformal", "naive"], eps=[0.1], seeds=4, model_dir=RESULTS)
    for name in ("merged", "merge_time", "min_headway", "violation"):
        np.testing.assert_array_equal(embedded[name], files[name])
    with pytest.raises(ValueError, match="made for scenario paper"):
        confmerge.make_policy("conformal", scenario="peak")


@pytest.mark.parametrize("name", ["one-sided", "joint", "monotone", "adaptive"])
def test_the_bounds_beyond_the_paper_ship_in_the_package(name):
    # The embedded reference calibration holds what every bound kind needs (the joint bound:
    # the platoon maxima), so these policies build without a checkout.
    spec = next(p for p in confmerge.policies() if p["name"] == name)
    assert spec["uses_eps"]
    policy = confmerge.make_policy(name, eps=0.05)
    env = confmerge.RampMergeEnv()
    env.reset(seed=3)
    policy.reset(env)
    _, _, term, trunc, info = env.step(policy.act(env))
    assert not (term or trunc) and info["step"] == 1


def test_every_planner_takes_the_clearance_gate_and_a_margin_scale():
    # One parameter set for every planner of the registry (baselines PLANNER_PARAMS): the
    # gate and the plan's clearance are switches, the margin scale a factor >= 0.
    for name in ("conformal", "naive", "gaussian", "conformal-gated", "conformal-rss"):
        spec = next(p for p in confmerge.policies() if p["name"] == name)
        assert {"gate", "gate_reaction", "margin_scale", "clearance"} <= set(spec["params"]), name
    rss = next(p for p in confmerge.policies() if p["name"] == "conformal-rss")
    assert rss["params"]["gate"][0] == 1.0 and rss["params"]["clearance"][0] == 1.0
    gated = confmerge.make_policy("conformal", model_dir=RESULTS, params={"gate": 1, "margin_scale": 0.5})
    assert gated.name == "conformal"
    with pytest.raises(ValueError, match="`gate` of `conformal` must be 0 \\(off\\) or 1 \\(on\\), got 2"):
        confmerge.make_policy("conformal", model_dir=RESULTS, params={"gate": 2})
    with pytest.raises(ValueError, match="margin_scale.*>= 0"):
        confmerge.make_policy("conformal-rss", model_dir=RESULTS, params={"margin_scale": -0.1})
    # The slot headway: on (1.05) for the space-safe planner, off for the paper's, refused below 0.
    assert rss["params"]["slot_headway"][0] == 1.05
    assert next(p for p in confmerge.policies() if p["name"] == "conformal")["params"]["slot_headway"][0] == 0.0
    with pytest.raises(ValueError, match="slot_headway.*>= 0"):
        confmerge.make_policy("conformal", model_dir=RESULTS, params={"slot_headway": -0.5})
    # The merge speed margin (1 m/s), the margin taper (12 s) and the kinematic horizon (2 s): on for the space-safe
    # planner, off for the paper's, finite and >= 0.
    paper = next(p for p in confmerge.policies() if p["name"] == "conformal")
    for name, default, refused in [("merge_speed_margin", 1.0, ">= 0 m/s"), ("margin_taper", 12.0, "finite time >= 0 s"),
                                    ("kinematic_horizon", 2.0, "finite time >= 0 s")]:
        assert rss["params"][name][0] == default
        assert paper["params"][name][0] == 0.0
        with pytest.raises(ValueError, match=f"{name}.*{refused}, got -2"):
            confmerge.make_policy("conformal-rss", model_dir=RESULTS, params={name: -2.0})
        for bad in (float("nan"), float("inf")):
            with pytest.raises(ValueError, match=f"{name}.*must be finite"):
                confmerge.make_policy("conformal-rss", model_dir=RESULTS, params={name: bad})
    # The gate's postponements are a column of every row (0 without a gate).
    table = confmerge.sweep(["conformal", "conformal-gated"], eps=[0.1], seeds=4, model_dir=RESULTS)
    assert (table["gate_postponements"][table["policy"] == "conformal"] == 0).all()
