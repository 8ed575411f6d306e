"""Sweeps on Ray against the local sweep, and the RLlib registration (no training)."""

import pathlib

import numpy as np
import pytest

import confmerge

ray = pytest.importorskip("ray")

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "results"
POLICIES = ["conformal", "naive", "adaptive", "greedy-shielded"]


def start_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)


@pytest.fixture(scope="module")
def local_ray():
    start_ray()
    yield
    ray.shutdown()


def assert_same_table(a, b):
    assert list(a) == list(b)
    for name in a:
        if a[name].dtype.kind == "f":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)  # NaN == NaN here
        else:
            assert (a[name] == b[name]).all(), name


def test_a_ray_sweep_equals_the_local_sweep_and_resumes_from_its_chunks(local_ray, tmp_path):
    local = confmerge.sweep(POLICIES, eps=[0.1, 0.05], seeds=30)
    options = {"chunk_size": 7, "num_cpus": 1, "cache_dir": str(tmp_path)}
    remote = confmerge.sweep(POLICIES, eps=[0.1, 0.05], seeds=30, executor="ray", ray_options=options)
    assert_same_table(local, remote)
    # Every finished chunk is on disk; a rerun reuses them (none is rewritten) ...
    chunks = sorted(tmp_path.glob("*/chunk*.npz"))
    assert len(chunks) == 5 + 1, chunks  # 30 seeds in chunks of 7, and the learning policy's cell
    stamps = {c: c.stat().st_mtime_ns for c in chunks}
    again = confmerge.sweep(POLICIES, eps=[0.1, 0.05], seeds=30, executor="ray", ray_options=options)
    assert_same_table(local, again)
    assert {c: c.stat().st_mtime_ns for c in chunks} == stamps
    # ... and one lost chunk is run again alone.
    chunks[0].unlink()
    resumed = confmerge.sweep(POLICIES, eps=[0.1, 0.05], seeds=30, executor="ray", ray_options=options)
    assert_same_table(local, resumed)
    assert chunks[0].exists() and all(c.stat().st_mtime_ns == stamps[c] for c in chunks[1:])


def test_a_cached_chunk_that_is_not_its_jobs_own_is_run_again(local_ray, tmp_path):
    from confmerge import distributed

    local = confmerge.sweep(["naive", "conformal"], eps=[0.1], seeds=12)
    options = {"chunk_size": 4, "num_cpus": 1, "cache_dir": str(tmp_path)}
    assert_same_table(local, confmerge.sweep(["naive", "conformal"], eps=[0.1], seeds=12, executor="ray", ray_options=options))
    chunks = sorted(tmp_path.glob("*/chunk*.npz"))
    assert len(chunks) == 3

    def read(path):
        with np.load(path) as data:
            return {k: data[k] for k in data.files if not k.startswith("__")}

    def damage(how):
        first, second = chunks[0].read_bytes(), chunks[1].read_bytes()
        if how == "swapped":
            chunks[0].write_bytes(second)
            chunks[1].write_bytes(first)
        else:
            table = read(chunks[0])
            with np.load(chunks[0]) as data:
                stamp = str(data["__fingerprint__"])
            if how == "edited":  # a value changed, the old checksum kept
                with np.load(chunks[0]) as data:
                    kept = {k: data[k] for k in data.files}
                kept["merge_time"] = kept["merge_time"] + 1.0
                np.savez(chunks[0], **kept)
                return
            if how == "doubled":  # rows doubled, with a checksum that matches them
                table = {k: np.concatenate([v, v]) for k, v in table.items()}
            elif how == "missing column":
                del table["merge_time"]
            elif how == "other seeds":
                table["seed"] = table["seed"] + np.uint64(1)
            distributed._save(chunks[0], table, stamp)

    for how in ["swapped", "edited", "doubled", "missing column", "other seeds"]:
        damage(how)
        again = confmerge.sweep(["naive", "conformal"], eps=[0.1], seeds=12, executor="ray", ray_options=options)
        assert_same_table(local, again)
        for c in chunks:  # every damaged chunk was run again and saved right
            assert distributed._load(c, str(np.load(c)["__fingerprint__"]), {**read(c)}) is not None, how


def test_a_damaged_calibration_is_named_by_its_file(local_ray, tmp_path):
    (tmp_path / "model.json").write_text((RESULTS / "model.json").read_text())
    (tmp_path / "calibration.bin").write_bytes((RESULTS / "calibration.bin").read_bytes()[:-7])
    with pytest.raises(ValueError, match=str(tmp_path / "calibration.bin")):
        confmerge.sweep(["conformal"], eps=[0.1], seeds=2, model_dir=str(tmp_path), executor="ray")


def test_a_killed_task_is_retried(local_ray, tmp_path, monkeypatch):
    marker = tmp_path / "killed"
    # Workers started from here on inherit the variable: the first task to start exits its
    # worker process, and ray.remote's max_retries runs it again.
    ray.shutdown()
    monkeypatch.setenv("CONFMERGE_RAY_FAIL_ONCE", str(marker))
    start_ray()
    try:
        remote = confmerge.sweep(["naive"], eps=[0.1], seeds=12, executor="ray", ray_options={"chunk_size": 4})
    finally:
        ray.shutdown()
        monkeypatch.delenv("CONFMERGE_RAY_FAIL_ONCE")
        start_ray()
    assert marker.exists(), "a worker was killed"
    assert_same_table(confmerge.sweep(["naive"], eps=[0.1], seeds=12), remote)


def test_repeated_seeds_and_empty_sweeps_match_the_local_sweep(local_ray):
    seeds = [10_000_005, 10_000_007, 10_000_005, 10_000_001]
    local = confmerge.sweep(["naive", "adaptive"], eps=[0.1], seeds=seeds)
    remote = confmerge.sweep(["naive", "adaptive"], eps=[0.1], seeds=seeds, executor="ray", ray_options={"chunk_size": 3})
    assert_same_table(local, remote)
    assert_same_table(confmerge.sweep([], eps=[0.1], seeds=3), confmerge.sweep([], eps=[0.1], seeds=3, executor="ray"))


def test_ray_sweep_rejects_bad_input(local_ray):
    with pytest.raises(ValueError, match="unknown policy"):
        confmerge.sweep(["nope"], eps=[0.1], seeds=3, executor="ray")
    with pytest.raises(ValueError, match="twice"):
        confmerge.sweep(["naive", "naive"], eps=[0.1], seeds=3, executor="ray")
    with pytest.raises(ValueError, match="chunk_size"):
        confmerge.sweep(["naive"], eps=[0.1], seeds=3, executor="ray", ray_options={"chunk_size": 0})
    with pytest.raises(ValueError, match="executor"):
        confmerge.sweep(["naive"], eps=[0.1], seeds=3, executor="dask")


def test_rllib_registration_makes_the_env_from_rays_registry(local_ray):
    import confmerge.rllib
    from ray.tune.registry import ENV_CREATOR, _global_registry

    name = confmerge.rllib.register()
    assert name == "confmerge/RampMerge-v0"
    env = _global_registry.get(ENV_CREATOR, name)({"flat_observation": True, "delta": 1.5})
    obs, info = env.reset(seed=confmerge.SWEEP_SEED_BASE)
    assert obs.shape == env.observation_space.shape and obs.ndim == 1
    assert env.unwrapped._config["delta"] == 1.5
    peak = confmerge.rllib.register("confmerge/RampMerge-Peak-v0", name="peak")
    assert isinstance(_global_registry.get(ENV_CREATOR, peak)({}).unwrapped, confmerge.RampMergeEnv)
    with pytest.raises(ValueError, match="unknown confmerge env id"):
        confmerge.rllib.register("CartPole-v1")


def test_evaluate_on_ray_equals_the_local_evaluation(local_ray, tmp_path):
    class ThresholdAgent:
        """A batched agent; a class of the test's own (pickled by value, as the workers cannot
        import this test module)."""

        def __init__(self, speed: float) -> None:
            self.speed = speed

        def predict(self, obs, deterministic=True):
            out = np.empty((obs.shape[0], 2))
            out[:, 0] = 0.5
            out[:, 1] = np.where(obs[:, 0, 1] > self.speed, 1.0, -1.0)
            return out, None

    agent = ThresholdAgent(19.0)
    local = confmerge.evaluate(agent, seeds=23, name="threshold", chunk_size=5)
    remote = confmerge.evaluate(agent, seeds=23, name="threshold", chunk_size=5, executor="ray", ray_options={"num_cpus": 1})
    assert_same_table(local, remote)
    # Behind the shield, the workers build it from the shipped model and calibration.
    shielded = confmerge.evaluate(agent, seeds=6, name="threshold", shield="conformal", chunk_size=3)
    remote = confmerge.evaluate(agent, seeds=6, name="threshold", shield="conformal", chunk_size=3, executor="ray")
    assert_same_table(shielded, remote)
    # The chunk cache is the driver's: a rerun on Ray after a local run reuses every chunk.
    cached = confmerge.evaluate(agent, seeds=10, name="threshold", chunk_size=5, cache_dir=str(tmp_path))
    agent.speed = float("nan")  # a changed agent would give other rows: none is asked for
    again = confmerge.evaluate(agent, seeds=10, name="threshold", chunk_size=5, cache_dir=str(tmp_path), executor="ray")
    assert_same_table(cached, again)
    with pytest.raises(ValueError, match="num_cpus"):
        confmerge.evaluate(agent, seeds=3, name="threshold", executor="ray", ray_options={"num_cpus": 0})


def test_seeds_beyond_two_to_the_63_stay_exact_on_ray_and_bad_ones_are_refused_before_dispatch(local_ray):
    seeds = [2**63 + 1, 2**63 + 2, 2**64 - 1]
    table = confmerge.sweep(["naive"], [0.1], seeds=seeds, executor="ray", ray_options={"chunk_size": 2})
    assert table["seed"].dtype == np.uint64 and [int(s) for s in table["seed"]] == seeds
    for bad, exception in (([-1], ValueError), ([2**64], ValueError), ("12", TypeError), ([1.5], TypeError)):
        with pytest.raises(exception, match="seeds"):
            confmerge.sweep(["naive"], [0.1], seeds=bad, executor="ray")
