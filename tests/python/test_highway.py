"""The highway-env scene (confmerge.highway) on a few short episodes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

highway = pytest.importorskip("confmerge.highway", reason="highway-env is not installed (pip install 'confmerge[highway]')")

import confmerge  # noqa: E402
from confmerge import _confmerge  # noqa: E402
from confmerge._binding import _config_json  # noqa: E402
from confmerge.policy import _tools  # noqa: E402

SEEDS = [confmerge.SWEEP_SEED_BASE + i for i in range(4)]


@pytest.fixture(scope="module")
def scene() -> highway.RampMergeScene:
    return highway.RampMergeScene()


def test_the_scene_starts_where_our_world_starts(scene: highway.RampMergeScene) -> None:
    for seed in SEEDS:
        cav, hdv_p, hdv_v = scene.start(seed)
        cav_p, cav_v, ref_p, ref_v = _confmerge.starting_state(scene.scenario_json, seed)
        assert cav == pytest.approx((cav_p, cav_v), abs=1e-9)
        assert hdv_p == pytest.approx(ref_p, abs=1e-9) and hdv_v == pytest.approx(ref_v, abs=1e-9)
        # highway-env's vehicles: the platoon in the lane the ramp joins, the CAV on the ramp.
        assert all(v.lane_index[2] == 1 for v in scene.platoon)
        assert scene.cav.lane_index[:2] == ("j", "k") and scene.cav.on_ramp
        # Candidates on highway-env's merging section, the last one short of its end.
        lane = scene.road.network.get_lane(("b", "c", 2))
        xs = [c + scene.offset for c in scene.candidates]
        assert lane.start[0] == pytest.approx(xs[0]) and xs[-1] < lane.end[0]
        # The road outlasts the episode: past its end highway-env's vehicles lose their leader.
        end = scene.road.network.get_lane(("c", "d", 1)).end[0]
        front = max(v.position[0] for v in scene.platoon)
        assert end - front > scene.scenario["time_limit"] * 35.0


def test_a_vehicle_sees_its_leader_across_a_segment_end(scene: highway.RampMergeScene) -> None:
    # The merging section starts at the first candidate, where the highway's lane segments meet:
    # without highway-env's connected-lane search a follower there would not see its leader.
    from highway_env.vehicle.behavior import IDMVehicle

    scene.start(SEEDS[0])
    road = scene.road
    before = road.network.get_lane(("a", "b", 1)).position(highway.MERGE_SECTION_X - 10.0, 0.0)
    after = road.network.get_lane(("b", "c", 1)).position(12.0, 0.0)
    follower, leader = IDMVehicle(road, before, speed=25.0), IDMVehicle(road, after, speed=25.0)
    road.vehicles.extend([follower, leader])
    front, _ = road.neighbour_vehicles(follower, follower.lane_index)
    assert front is leader
    scene.start(SEEDS[0])


def test_policies_run_in_highway_env_and_merge_at_the_candidate(scene: highway.RampMergeScene) -> None:
    tools = _tools(None, {}, "paper")
    for policy in ["conformal", "naive", "gap-acceptance"]:
        for seed in SEEDS[:2]:
            cav, hdv_p, hdv_v = scene.start(seed)
            episode = tools.external_episode(policy, 0.1, [], seed, cav, hdv_p, hdv_v)
            merged_at = None
            steps = 0
            while not episode.done:
                accel, merge, after = episode.command()
                assert math.isfinite(accel) and after is not None or not scene.cav.on_ramp
                if scene.cav.on_ramp:
                    p0, v0, lane = episode.cav
                    assert lane == "ramp"
                    scene.cav.follow(p0, v0, accel, after, scene.dt)
                scene.simulate_step()
                merged, failed, collision, settled = episode.advance(
                    scene._cav_state(), scene.hdv_positions(), scene.hdv_speeds(), scene.collision()
                )
                if scene.cav.on_ramp:
                    # The ego stands where the Rust view integrated it (eq. (1)), to the bit.
                    assert scene._cav_state()[0] + scene.offset == pytest.approx(episode.cav[0] + scene.offset, abs=1e-9)
                if merged:
                    merged_at = episode.cav[0]
                    scene.cav.start_merge()
                steps += 1
            row = episode.row()
            assert row is not None and row["policy"] == [policy]
            assert bool(row["merged"][0]) and not bool(row["truncated"][0]), (policy, seed)
            # Merged at a candidate (crossed in the last ramp step) and then changed lane in
            # highway-env: the ego ends in the highway lane.
            c = scene.candidates[int(row["candidate"][0])]
            assert merged_at is not None and merged_at >= c - 1e-6 and merged_at - c < 4.0
            assert scene.cav.lane_index[2] == 1, "highway-env's controller took the CAV into the highway lane"
            assert row["missed_candidates"][0] == 0
            assert steps == round(float(scene.time) / scene.dt)


def test_run_and_sweep_give_the_same_rows_in_any_number_of_processes() -> None:
    one = highway.run("conformal", 0.1, SEEDS[0])
    assert one["seed"] == SEEDS[0] and one["merged"]
    seeds = SEEDS[:3]
    table = highway.sweep(["conformal", "naive", "adaptive"], [0.1], seeds, processes=1)
    forked = highway.sweep(["conformal", "naive", "adaptive"], [0.1], seeds, processes=2)
    a, b = table.columns(), forked.columns()
    assert a["policy"] == ["conformal"] * 3 + ["naive"] * 3 + ["adaptive"] * 3
    assert list(a["seed"]) == seeds * 3
    for k in a:
        assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])) or all(
            (x == y) or (isinstance(x, float) and math.isnan(x) and math.isnan(y)) for x, y in zip(a[k], b[k])
        ), k
    assert a["merge_time"][0] == pytest.approx(one["merge_time"])
    # The online bound's cell starts from a fresh policy (and carries its level on from there,
    # as in our sweeps: bench/tests/external.rs checks that chain against sweep_episodes).
    fresh = highway.run("adaptive", 0.1, seeds[0])
    assert a["policy"][6] == "adaptive" and a["merge_time"][6] == pytest.approx(fresh["merge_time"])
    assert highway.sweep(["naive"], [0.1], []).columns() == confmerge.sweep(["naive"], [0.1], [])  # {} as ours


def test_an_episode_goes_on_with_its_policy_only_when_over(scene: highway.RampMergeScene) -> None:
    tools = _tools(None, {}, "paper")
    cav, hdv_p, hdv_v = scene.start(SEEDS[0])
    episode = tools.external_episode("naive", 0.1, [], SEEDS[0], cav, hdv_p, hdv_v)
    with pytest.raises(ValueError, match="not over"):
        episode.next_episode(SEEDS[1], cav, hdv_p, hdv_v)
    with pytest.raises(ValueError, match="not over"):
        episode.row_csv()
    scene.drive(episode)
    first = episode.row_csv()
    cav, hdv_p, hdv_v = scene.start(SEEDS[1])
    episode.next_episode(SEEDS[1], cav, hdv_p, hdv_v)
    scene.drive(episode)
    assert episode.row()["seed"][0] == SEEDS[1] and first != episode.row_csv()


def test_collection_writes_a_data_set_the_trainer_reads(tmp_path) -> None:
    path = tmp_path / "data.json"
    n = highway.collect([0, 1, 2], str(path), processes=2)
    data = json.loads(path.read_text())
    assert len(data["trajectories"]) == n > 0
    assert data["dt"] == 0.1 and len(data["candidates"]) == 10
    first = data["trajectories"][0]
    assert len(first["obs"][0]) == 8 and len(first["targets"]) == 10 * len(first["obs"])
    # Time to arrival decreases by dt along a trajectory where known.
    targets = np.array([np.nan if t is None else t for t in first["targets"]], dtype=float).reshape(-1, 10)
    diffs = np.diff(targets, axis=0)
    assert np.nanmax(np.abs(diffs + 0.1)) < 1e-4


def test_written_tables_and_bad_input(tmp_path) -> None:
    table = highway.sweep(["naive"], [0.1], 2)
    markdown = table.write(str(tmp_path / "sweep"), "highway-env")
    assert markdown.startswith("**highway-env**") and "| naive |" in markdown
    assert (tmp_path / "sweep" / "episodes.csv").read_text().count("\n") == 3
    with pytest.raises(ValueError, match="hidden state"):
        highway.sweep(["oracle"], [0.1], 1)
    with pytest.raises(ValueError, match="twice"):
        highway.sweep(["naive", "naive"], [0.1], 1)
    with pytest.raises(ValueError, match="no inflow"):
        highway.RampMergeScene("inflow")
    with pytest.raises(ValueError, match="unknown policy|unknown"):
        highway.sweep(["nonsense"], [0.1], 1)
    with pytest.raises(ValueError, match="frames_per_step"):
        highway.RampMergeScene(frames_per_step=0)
    with pytest.raises(ValueError):
        highway.RampMergeScene(dt=-1.0)
    tools = _tools(None, {}, "paper")
    with pytest.raises(ValueError, match="front of the platoon first"):
        tools.external_episode("naive", 0.1, [], 1, (0.0, 20.0), [10.0, 20.0], [25.0, 25.0])
    with pytest.raises(ValueError, match="HDV positions: value 0 is NaN"):
        episode = tools.external_episode("naive", 0.1, [], 1, (0.0, 20.0), [10.0], [25.0])
        episode.command()
        episode.advance((0.0, 0.0), [float("nan")], [25.0], False)
    with pytest.raises(ValueError, match="never removed"):
        episode = tools.external_episode("naive", 0.1, [], 1, (0.0, 20.0), [10.0], [25.0])
        episode.advance((0.0, 0.0), [], [], False)
    data = _confmerge.RecordedData(scene_config())
    with pytest.raises(ValueError, match="another scenario"):
        data.extend_json('{"candidates": [1.0], "dt": 0.1, "trajectories": []}')
    # A measured or unfinished episode is refused and stays usable.
    episode = tools.external_episode("naive", 0.1, [], 1, (0.0, 20.0), [10.0], [25.0])
    with pytest.raises(ValueError, match="measured"):
        data.add(episode)
    episode.command()


def scene_config() -> str:
    return _config_json({}, "paper")
