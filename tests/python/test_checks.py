"""Bad arguments at every Python entry point: one table of (entry point, argument, bad value,
exception, message), each refused before anything runs, with the argument named. The checks
themselves live in one place (`confmerge._checks`); this table is what they promise."""

import gymnasium
import numpy as np
import pytest

import confmerge
from confmerge import _checks

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def env(**kwargs):
    return confmerge.RampMergeEnv(**kwargs)


def reset(**kwargs):
    return confmerge.RampMergeEnv().reset(**kwargs)


def vec_reset(seed):
    return confmerge.RampMergeVecEnv(num_envs=2).reset(seed=seed)


def vec_step(actions):
    vec = confmerge.RampMergeVecEnv(num_envs=2)
    vec.reset(seed=0)
    return vec.step(actions)


def configure(config):
    return confmerge.RampMergeEnv().configure(config)


CASES = [
    # (entry point, call, exception, message naming the argument)
    ("RampMergeEnv", lambda: env(flat_observation="False"), TypeError, "flat_observation"),
    ("RampMergeEnv", lambda: env(clip_actions="no"), TypeError, "clip_actions"),
    ("RampMergeEnv", lambda: env(render_modes="False"), TypeError, "render_modes"),
    ("RampMergeEnv", lambda: env(clip_actions=1), TypeError, "clip_actions"),
    ("RampMergeEnv", lambda: env(render_width=-5), ValueError, "render_width"),
    ("RampMergeEnv", lambda: env(render_width=2.5), TypeError, "render_width"),
    ("RampMergeEnv", lambda: env(render_span=float("nan")), ValueError, "render_span"),
    ("RampMergeEnv", lambda: env(dt=float("nan")), ValueError, "dt"),
    ("RampMergeEnv", lambda: env(cav_u_max="fast"), ValueError, "cav_u_max"),
    ("RampMergeEnv", lambda: env(hdv_count_min=5.5), ValueError, "hdv_count_min"),
    ("configure", lambda: configure({"render_width": "abc"}), TypeError, "render_width"),
    ("configure", lambda: configure({"render_width": -1}), ValueError, "render_width"),
    ("configure", lambda: configure("x"), TypeError, "config"),
    ("reset", lambda: reset(seed="12"), TypeError, "seed"),
    ("reset", lambda: reset(seed=1.5), TypeError, "seed"),
    ("reset", lambda: reset(seed=True), TypeError, "seed"),
    ("reset", lambda: reset(seed=-1), ValueError, "seed"),
    ("reset", lambda: reset(seed=2**64), ValueError, "seed"),
    ("reset", lambda: reset(options="x"), TypeError, "options"),
    ("reset", lambda: reset(options={"config": "x"}), TypeError, "config"),
    ("make_vec", lambda: gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=2.5), TypeError, "num_envs"),
    ("make_vec", lambda: gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=-1), ValueError, "num_envs"),
    ("make_vec", lambda: gymnasium.make_vec("confmerge/RampMerge-v0", num_envs=10**9), ValueError, "num_envs"),
    ("RampMergeVecEnv", lambda: confmerge.RampMergeVecEnv(num_envs=2, flat_observation="no"), TypeError, "flat_observation"),
    ("RampMergeVecEnv.reset", lambda: vec_reset("12"), TypeError, "seed"),
    ("RampMergeVecEnv.reset", lambda: vec_reset(2**64 - 1), ValueError, "seed"),
    ("RampMergeVecEnv.reset", lambda: vec_reset([1]), ValueError, "one seed per env"),
    ("RampMergeVecEnv.reset", lambda: vec_reset(np.array(1.5)), TypeError, "seed"),
    ("RampMergeVecEnv.step", lambda: vec_step(np.zeros(2)), ValueError, "shape"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds=-5), ValueError, "seeds"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds="12"), TypeError, "seeds"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds=True), TypeError, "seeds"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds=[1.5]), TypeError, "seeds"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds=[-1]), ValueError, "seeds"),
    ("sweep", lambda: confmerge.sweep(["conformal"], [], seeds=2), ValueError, "eps"),
    ("sweep", lambda: confmerge.sweep(["naive"], [1.5], seeds=2), ValueError, "eps"),
    ("sweep", lambda: confmerge.sweep(["naive"], [0.1], seeds=2, shift="False"), TypeError, "shift"),
    ("sweep", lambda: confmerge.sweep("naive", [0.1], seeds=2), TypeError, "policies"),
    ("make_policy", lambda: confmerge.make_policy("naive", params={"x": "a"}), TypeError, "params"),
    ("make_policy", lambda: confmerge.make_policy("naive", eps="0.1"), TypeError, "eps"),
    ("record_video", lambda: confmerge.record_video("/tmp/x.gif", seed=1.7), TypeError, "seed"),
    ("record_video", lambda: confmerge.record_video("/tmp/x.gif", show_modes="no"), TypeError, "show_modes"),
    ("record_video", lambda: confmerge.record_video("/tmp/x.gif", width=0), ValueError, "width"),
    ("evaluate", lambda: confmerge.evaluate(lambda o: np.zeros(2), seeds="12"), TypeError, "seeds"),
    ("evaluate", lambda: confmerge.evaluate(lambda o: np.zeros(2), seeds=2, num_envs=True), TypeError, "num_envs"),
    ("evaluate", lambda: confmerge.evaluate(lambda o: np.zeros(2), seeds=2, flat_observation="no"), TypeError, "flat_observation"),
    ("conformal_bound", lambda: confmerge.conformal_bound(None, 0.1), TypeError, "scores"),
    ("conformal_bound", lambda: confmerge.conformal_bound("123", 0.1), TypeError, "scores"),
    ("conformal_bound", lambda: confmerge.conformal_bound([1.0, "a"], 0.1), TypeError, "scores must hold numbers"),
    ("conformal_bound", lambda: confmerge.conformal_bound([[1.0, 2.0]], 0.1), ValueError, "scores"),
    ("conformal_bound", lambda: confmerge.conformal_bound([True, False], 0.1), TypeError, "scores"),
    ("conformal_bound", lambda: confmerge.conformal_bound([1.0, 2.0], "0.1"), TypeError, "eps"),
    ("conformal_bound", lambda: confmerge.conformal_bound([1.0, float("nan")], 0.1), ValueError, "NaN"),
    ("sweep", lambda: confmerge.sweep([1], [0.1], seeds=2), TypeError, "policies\\[0\\]"),
    ("sweep", lambda: confmerge.sweep(None, [0.1], seeds=2), TypeError, "policies"),
    ("compare", lambda: confmerge.compare(confmerge.sweep(["naive"], [0.1], seeds=1), baseline={"x": 1}), TypeError, "baseline"),
]

#: highway-env's entry points (where it is installed).
HIGHWAY_CASES = [
    (lambda h: h.sweep(["naive"], seeds=-3), ValueError, "seeds"),
    (lambda h: h.sweep(["naive"], seeds=2.7), TypeError, "seeds"),
    (lambda h: h.sweep(["naive"], seeds=2, processes=0), ValueError, "processes"),
    (lambda h: h.collect("12", "/tmp/x.json"), TypeError, "seeds"),
    (lambda h: h.sweep([None], seeds=2), TypeError, "policies\\[0\\]"),
    (lambda h: h.report("/nonexistent/highway-study"), FileNotFoundError, "no such folder"),
]


def test_the_highway_report_names_a_damaged_summary(tmp_path):
    highway = pytest.importorskip("confmerge.highway", reason="highway-env is not installed")
    folder = tmp_path / highway.STUDY_SWEEPS[0][0]
    folder.mkdir()
    (folder / "summary.csv").write_text("policy,episodes\nnaive,10\n")
    with pytest.raises(ValueError, match="no column 'success_rate'"):
        highway.report(str(tmp_path))
    header = "policy,episodes," + ",".join(highway.REPORT_COLUMNS)
    (folder / "summary.csv").write_text(header + "\nnaive,10," + ",".join(["0.5"] * 7) + ",abc\n")
    with pytest.raises(ValueError, match="summary.csv:2: mean_merge_time is not a number"):
        highway.report(str(tmp_path))
    (folder / "summary.csv").write_text(header + "\nnaive,10," + ",".join(["0.5"] * 8) + "\n")
    assert "| naive |" in highway.report(str(tmp_path))


@pytest.mark.parametrize("entry,call,exception,message", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_a_bad_argument_is_refused_with_its_name(entry, call, exception, message):
    with pytest.raises(exception, match=message):
        call()


@pytest.mark.parametrize("call,exception,message", HIGHWAY_CASES)
def test_a_bad_argument_to_the_highway_scene_is_refused_with_its_name(call, exception, message):
    highway = pytest.importorskip("confmerge.highway", reason="highway-env is not installed")
    with pytest.raises(exception, match=message):
        call(highway)


def test_numpy_scalars_are_the_numbers_they_hold():
    # A numpy scalar in a config, a seed count or a seed list is taken as its value.
    a = confmerge.RampMergeEnv(dt=np.float64(0.1), render_width=np.int64(480))
    b = confmerge.RampMergeEnv(dt=0.1, render_width=480)
    assert a.config == b.config
    obs_a, _ = a.reset(seed=np.int64(3))
    obs_b, _ = b.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    one = confmerge.sweep(["naive"], [0.1], seeds=np.int64(2))
    two = confmerge.sweep(["naive"], np.array([0.1]), seeds=[confmerge.SWEEP_SEED_BASE, confmerge.SWEEP_SEED_BASE + 1])
    np.testing.assert_array_equal(one["merge_time"], two["merge_time"])
    assert _checks.count("n", 3.0) == 3, "a float without a fraction is a count"
    # A 0-d array is one seed, not a count; a switch may be a bool; eps may be empty when no
    # policy takes one.
    vec = confmerge.RampMergeVecEnv(num_envs=2)
    np.testing.assert_array_equal(vec.reset(seed=np.array(5))[0], vec.reset(seed=5)[0])
    assert confmerge.make_policy("conformal", params={"gate": True}).name
    assert len(confmerge.sweep(["naive"], [], seeds=2)["seed"]) == 2


def test_seeds_beyond_two_to_the_63_stay_exact_unsigned_integers():
    seeds = [2**63 + 1, 2**63 + 2, 2**64 - 1]
    table = confmerge.sweep(["naive"], [0.1], seeds=seeds)
    assert table["seed"].dtype == np.uint64
    assert [int(s) for s in table["seed"]] == seeds


def test_processes_are_capped_by_the_work_and_the_machine(monkeypatch):
    import multiprocessing

    highway = pytest.importorskip("confmerge.highway", reason="highway-env is not installed")
    started = []
    real = multiprocessing.get_context

    def spy(method):
        ctx = real(method)

        class Counting:
            def Pool(self, n):  # noqa: N802  (multiprocessing's name)
                started.append(n)
                return ctx.Pool(n)

        return Counting()

    monkeypatch.setattr(multiprocessing, "get_context", spy)
    out = highway._map(abs, [-1, -2], 200)
    assert out == [1, 2]
    assert all(n <= 2 for n in started), started
