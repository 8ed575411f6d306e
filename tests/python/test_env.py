import json
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import confmerge
from confmerge._binding import _config_json


@pytest.mark.parametrize("flat", [False, True])
def test_check_env_passes_without_warnings(flat):
    env = gymnasium.make("confmerge/RampMerge-v0", flat_observation=flat).unwrapped
    assert env.action_space.dtype == np.float32 and env.observation_space.dtype == np.float32
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)


def test_flat_observations_are_the_rows_laid_end_to_end():
    grid = confmerge.RampMergeEnv()
    flat = confmerge.RampMergeEnv(flat_observation=True)
    assert flat.observation_space.shape == (int(np.prod(grid.observation_space.shape)),)
    o1, _ = grid.reset(seed=3)
    o2, _ = flat.reset(seed=3)
    np.testing.assert_array_equal(o1.reshape(-1), o2)
    action = np.array([0.3, -1.0], dtype=np.float32)
    for _ in range(30):
        o1, *_ = grid.step(action)
        o2, *_ = flat.step(action)
        np.testing.assert_array_equal(o1.reshape(-1), o2)
    vec = confmerge.RampMergeVecEnv(num_envs=3, flat_observation=True)
    ov, _ = vec.reset(seed=3)
    assert ov.shape == (3, o2.size) and vec.single_observation_space == flat.observation_space
    np.testing.assert_array_equal(ov[0], flat.reset(seed=3)[0])


def test_passive_checker_silent_over_a_whole_episode():
    env = gymnasium.make("confmerge/RampMerge-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=3)
        env.action_space.seed(3)
        for _ in range(700):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                break
    assert term or trunc


def run(env, seed, steps=200):
    obs, _ = env.reset(seed=seed)
    trace = [obs.copy()]
    for k in range(steps):
        obs, r, term, trunc, info = env.step(np.array([np.sin(k / 7.0), 1.0 if k > 60 else -1.0]))
        trace.append((obs.copy(), r, term, trunc, info.get("merge_time")))
        if term or trunc:
            break
    return trace


def test_same_seed_same_episode_different_seed_different():
    a = run(confmerge.RampMergeEnv(), 5)
    b = run(confmerge.RampMergeEnv(), 5)
    c = run(confmerge.RampMergeEnv(), 6)
    assert repr(a) == repr(b)
    assert repr(a) != repr(c)


def test_make_vec_matches_sync_vector_env_step_for_step():
    n = 4
    vec = gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=n)
    assert isinstance(vec.unwrapped, confmerge.RampMergeVecEnv) or isinstance(vec, confmerge.RampMergeVecEnv)
    sync = gymnasium.vector.SyncVectorEnv([lambda: confmerge.RampMergeEnv() for _ in range(n)], autoreset_mode=gymnasium.vector.AutoresetMode.NEXT_STEP)
    o1, _ = vec.reset(seed=10)
    o2, _ = sync.reset(seed=10)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = rng.uniform(-1, 1, size=(n, 2))
        r1 = vec.step(a)
        r2 = sync.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_array_equal(x, y)
        for key in ("merge_time", "cav_position"):
            m1 = r1[4]["_" + key]
            np.testing.assert_array_equal(m1, r2[4].get("_" + key, np.zeros(n, bool)))
            if m1.any():
                np.testing.assert_array_equal(r1[4][key][m1], r2[4][key][m1])


def test_same_step_autoreset_matches_a_sync_vector_env_of_single_envs():
    n = 4
    mode = gymnasium.vector.AutoresetMode.SAME_STEP
    vec = gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=n, autoreset_mode=mode)
    assert vec.metadata["autoreset_mode"] == mode
    sync = gymnasium.vector.SyncVectorEnv([lambda: confmerge.RampMergeEnv() for _ in range(n)], autoreset_mode=mode)
    o1, _ = vec.reset(seed=10)
    o2, _ = sync.reset(seed=10)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(1)
    endings = 0
    for _ in range(1000):
        a = rng.uniform(-1, 1, size=(n, 2))
        a[:, 1] = 1.0  # request the merge: episodes end often
        r1 = vec.step(a)
        r2 = sync.step(a)
        for x, y in zip(r1[:4], r2[:4]):
            np.testing.assert_array_equal(x, y)
        i1, i2 = r1[4], r2[4]
        np.testing.assert_array_equal(i1.get("_final_obs", np.zeros(n, bool)), i2.get("_final_obs", np.zeros(n, bool)))
        if "_final_obs" in i2:
            done = i2["_final_obs"]
            endings += int(done.sum())
            for k in np.flatnonzero(done):  # object arrays of observations, as Gymnasium builds them
                np.testing.assert_array_equal(i1["final_obs"][k], i2["final_obs"][k])
            f1, f2 = i1["final_info"], i2["final_info"]
            for key in ("time", "step", "merged", "violation", "collision", "cav_position", "num_hdvs"):
                np.testing.assert_array_equal(f1[key][done], f2[key][done], err_msg=key)
            np.testing.assert_array_equal(f1["_merge_time"], f2.get("_merge_time", np.zeros(n, bool)))
    assert endings > 10, endings
    with pytest.raises(ValueError, match="autoreset_mode"):
        confmerge.RampMergeVecEnv(num_envs=2, autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED)


def test_render_frame_shape_and_not_blank():
    env = confmerge.RampMergeEnv(render_mode="rgb_array")
    env.reset(seed=1)
    frame = env.render()
    assert frame.shape == (320, 960, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 10
    small = confmerge.RampMergeEnv(render_mode="rgb_array", render_width=480, render_height=160, render_span=60.0)
    small.reset(seed=1)
    assert small.render().shape == (160, 480, 3)
    env.close()
    env.close()


def test_render_draws_the_plan_of_the_policy_it_is_given():
    env = gymnasium.make("confmerge/RampMerge-v0", render_mode="rgb_array")
    policy = confmerge.make_policy("conformal", eps=0.1)
    env.reset(seed=4)
    policy.reset(env)
    for _ in range(20):
        env.step(policy.act(env))
    plain = env.render()
    env.unwrapped.render_policy = policy
    planned = env.render()
    assert (plain != planned).any(), "the plan (candidate, slot, bounds, panel text) is drawn"
    env.step(np.array([0.0, -1.0]))  # a step the policy did not plan: its old plan is not drawn
    env.unwrapped.render_policy = None
    again = env.render()
    env.unwrapped.render_policy = policy
    np.testing.assert_array_equal(again, env.render())


def test_record_video_writes_a_gif_of_the_episode(tmp_path):
    path = tmp_path / "episode.gif"
    row = confmerge.record_video(str(path), policy="conformal", eps=0.1, seed=10000004, fps=5.0, width=320, height=120)
    data = path.read_bytes()
    assert data[:6] == b"GIF89a" and data[-1:] == b"\x3b"
    assert row["seed"] == 10000004 and row["merged"] and row["frames"] >= 10
    # Two steps per frame at 5 fps (dt 0.1 s), plus the last state.
    max_steps = confmerge.RampMergeEnv()._env.max_steps
    assert row["frames"] <= max_steps // 2 + 2
    with pytest.raises(ValueError, match="gif"):
        confmerge.record_video(str(tmp_path / "episode.mp4"))
    with pytest.raises(ValueError, match="fps"):
        confmerge.record_video(str(path), fps=0.0)
    with pytest.raises(ValueError, match="render size"):
        confmerge.record_video(str(path), width=10)


def test_bad_input_raises_clear_exceptions():
    env = confmerge.RampMergeEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    env.step(np.array([2.0, 0.0]))  # clipped to 1.0: clip_actions is on by default
    strict = confmerge.RampMergeEnv(clip_actions=False)
    strict.reset(seed=0)
    with pytest.raises(ValueError, match="outside"):
        strict.step(np.array([2.0, 0.0]))
    with pytest.raises(ValueError, match="unknown observation"):
        confmerge.RampMergeEnv(observation="pixels")
    with pytest.raises(ValueError, match="unknown field"):
        confmerge.RampMergeEnv(dtt=0.1)
    with pytest.raises(ValueError, match="cav_v_min"):
        confmerge.RampMergeEnv(cav_v_min=-1.0)
    with pytest.raises(ValueError, match="hdv_count_max"):
        env.reset(options={"config": {"hdv_count_max": 1000}})


def test_vector_env_before_reset_raises_runtime_error():
    vec = gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((2, 2)))
    vec.reset(seed=1)
    with pytest.raises(ValueError, match="env 1"):
        vec.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))


def test_named_scenarios_have_gymnasium_ids_and_kwargs_override_them():
    names = [s["name"] for s in confmerge.scenarios()]
    assert names[0] == "paper" and {"peak", "dense", "distracted"} <= set(names)
    peak = gymnasium.make("confmerge/RampMerge-Peak-v0")
    assert peak.unwrapped._scenario == "peak"
    assert confmerge.default_config("peak")["idm_time_headway_max"] == 1.0
    assert confmerge.default_config() == confmerge.default_config("paper")
    env = gymnasium.make("confmerge/RampMerge-Dense-v0", delta=1.5)
    cfg = json.loads(_confmerge_config(env))
    assert cfg["delta"] == 1.5 and cfg["hdv_count_max"] == 12, "the preset's values stay"
    with pytest.raises(ValueError, match="unknown scenario"):
        confmerge.RampMergeEnv(scenario="rush")
    vec = gymnasium.make_vec("confmerge/RampMerge-Distracted-v0", num_envs=2)
    vec.reset(seed=0)


def test_inflow_scenario_brings_vehicles_during_the_episode():
    assert "inflow" in [s["name"] for s in confmerge.scenarios()]
    env = gymnasium.make("confmerge/RampMerge-Inflow-v0")
    _, info = env.reset(seed=3)
    start = info["num_hdvs"]
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([-0.6, -1.0]))
        done = terminated or truncated
    assert info["num_hdvs"] > start, "inflow vehicles entered"
    plain = gymnasium.make("confmerge/RampMerge-v0")
    _, info = plain.reset(seed=3)
    assert confmerge.default_config("inflow")["inflow_rate"] > 0
    assert confmerge.default_config()["inflow_rate"] == 0


def _confmerge_config(env):
    return _config_json(env.unwrapped._config, env.unwrapped._scenario)


def test_config_kwargs_and_reset_options():
    env = confmerge.RampMergeEnv(obs_vehicles=4)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5, 4)
    obs, _ = env.reset(seed=0, options={"config": {"obs_vehicles": 2}})
    assert obs.shape == (3, 4)


def test_conformal_bound_function():
    scores = np.arange(1.0, 10.0)
    assert confmerge.conformal_bound(scores, 0.1) == 9.0
    assert confmerge.conformal_bound(scores[:8], 0.1) == float("inf")
    with pytest.raises(ValueError):
        confmerge.conformal_bound(scores, 1.5)
    # Lists work, and eps with many digits keeps the exact rank (it used to return 2.0).
    assert confmerge.conformal_bound([1.0, 2.0, 3.0], 1e-40) == float("inf")
    assert confmerge.conformal_bound([1, 2, 3, 4, 5, 6, 7, 8, 9], 0.1) == 9.0
    with pytest.raises(ValueError, match="NaN"):
        confmerge.conformal_bound([1.0, float("nan")], 0.1)


def test_render_size_is_limited():
    env = confmerge.RampMergeEnv(render_mode="rgb_array")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="render size"):
        env.unwrapped._env.render(100000, 100000, 100.0, False)
    with pytest.raises(ValueError, match="render_span"):
        confmerge.RampMergeEnv(render_mode="rgb_array", render_span=float("nan")).render()
    assert env.render().shape == (320, 960, 3)


def test_make_with_module_prefix_and_time_limit():
    env = gymnasium.make("confmerge:confmerge/RampMerge-v0")
    assert isinstance(env.unwrapped, confmerge.RampMergeEnv)
    # The env truncates itself at the scenario's time limit, whatever it is.
    long = gymnasium.make("confmerge/RampMerge-v0", time_limit=100.0)
    long.reset(seed=1)
    steps = 0
    while True:
        steps += 1
        # Slow down and never merge: the episode runs until the time limit or a failed merge.
        _, _, term, trunc, info = long.step(np.array([-0.7, -1.0]))
        if term or trunc:
            break
    assert trunc and steps == 1000 or (term and info["failed_merge"]), (steps, info)


def test_info_times_are_rounded_and_the_vector_info_has_the_single_env_keys():
    env = gymnasium.make("confmerge/RampMerge-v0")
    _, info = env.reset(seed=0)
    for _ in range(136):
        _, _, terminated, truncated, info = env.step(np.array([0.0, -1.0]))
        if terminated or truncated:
            break
    assert info["time"] == round(info["step"] * 0.1, 9), info["time"]
    assert repr(info["time"]).count("0000000") == 0, repr(info["time"])
    vec = gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=2)
    _, vinfo = vec.reset(seed=0)
    single_keys = {"time", "step", "merged", "merge_time", "merge_candidate", "min_headway", "violation",
                   "collision", "failed_merge", "settled", "cav_position", "cav_speed", "cav_accel", "num_hdvs", "rewards"}
    assert single_keys >= set(info), set(info) - single_keys
    assert {k for k in vinfo if not k.startswith("_")} == single_keys


def test_safety_shield_replaces_unsafe_actions_and_says_so():
    from confmerge.wrappers import SafetyShield

    env = SafetyShield(gymnasium.make("confmerge/RampMerge-v0"), bound="conformal", eps=0.1)
    obs, info = env.reset(seed=10_000_002)
    assert info["shield_acted"] is False and env.observation_space == env.unwrapped.observation_space
    greedy = np.array([1.0, 1.0], dtype=np.float32)  # full acceleration, merge whenever crossing
    acted = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(greedy)
        acted += info["shield_acted"]
        if info["shield_acted"]:
            assert not np.array_equal(info["shield_action"], greedy)
        if terminated or truncated:
            break
    assert acted == env.interventions > 0
    assert info["merged"] and not info["violation"] and not info["collision"]
    # The reference planner's own actions pass untouched.
    policy = confmerge.make_policy("conformal", eps=0.1)
    env.reset(seed=10_000_003)
    policy.reset(env)
    while True:
        action = policy.act(env)
        *_, terminated, truncated, info = env.step(action)
        assert not info["shield_acted"]
        if terminated or truncated:
            break
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    env.reset(seed=10_000_004)
    env.step(np.array([1.7, -3.0]))  # out of range: clipped, as the env itself does by default
    with pytest.raises(TypeError, match="RampMergeEnv"):
        SafetyShield(gymnasium.make("CartPole-v1"))


@pytest.mark.parametrize("observation", ["raw", "kinematics"])
@pytest.mark.parametrize("flat", [False, True])
@pytest.mark.parametrize("clip", [False, True])
def test_check_env_is_clean_in_every_mode(observation, flat, clip):
    env = gymnasium.make("confmerge/RampMerge-v0", observation=observation, flat_observation=flat, clip_actions=clip).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)


def test_highway_env_conventions_config_configure_default_config_and_rewards():
    defaults = confmerge.RampMergeEnv.default_config()
    assert defaults["observation"] == "raw" and defaults["clip_actions"] is True and defaults["delta"] == 1.0
    env = gymnasium.make("confmerge/RampMerge-v0")
    assert env.unwrapped.config == defaults
    env.unwrapped.configure({"observation": "kinematics", "delta": 1.5})
    assert env.unwrapped.config["observation"] == "raw", "configure takes effect at the next reset"
    obs, info = env.reset(seed=3)
    assert env.unwrapped.config["observation"] == "kinematics" and env.unwrapped.config["delta"] == 1.5
    assert obs.shape[1] == 5 and np.abs(obs).max() <= 1.0
    assert set(info["rewards"]) == {"time", "acceleration", "merge", "violation", "collision", "failed_merge"}
    assert sum(info["rewards"].values()) == 0.0
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.array([0.5, 1.0], dtype=np.float32))
        assert sum(info["rewards"].values()) == pytest.approx(reward, abs=1e-12)
        total += info["rewards"]["merge"]
        if terminated or truncated:
            break
    assert total == 10.0, "the merge bonus, once"
    with pytest.raises(ValueError, match="unknown config keys"):
        env.unwrapped.configure({"dtt": 0.1})
    with pytest.raises(ValueError, match="cav_v_min"):
        env.unwrapped.configure({"cav_v_min": -1.0})
    vec = confmerge.RampMergeVecEnv(num_envs=2, observation="kinematics")
    vobs, vinfo = vec.reset(seed=3)
    assert vobs.shape == (2,) + obs.shape and set(vinfo["rewards"]) >= {"time", "_time"}
