"""The same policies in highway-env's merge scene (``pip install 'confmerge[highway]'``).

Description
    highway-env's merge road (``ConnectedLaneMergeGenericEnv``: a two-lane highway, a ramp that converges
    on a sine curve and runs beside the right lane, an obstacle where it ends) with the CAV on
    the ramp and a platoon of highway-env ``IDMVehicle`` s in the lane it joins, driven by
    highway-env's IDM and checked by its collision test. The merging section holds the
    scenario's ``L`` candidates at the scenario's spacing. The platoon starts where episode
    ``seed`` of our world starts it (``confmerge._confmerge.starting_state``): the same
    positions and speeds, highway-env's drivers (``randomize_behavior`` from its seeded
    ``np_random``, desired speed the initial speed, lane changes off so that the platoon the
    CAV merges into stays one, as the paper's does).

    The CAV is ours in either world: on the ramp it is the paper's double integrator, placed on
    the ramp's centre line where the Rust view (``ObservedTraffic``) integrates it, so that a
    merge request lands on the candidate it aimed at. When it merges, highway-env drives it:
    its steering controller changes lane and its IDM follows the new leader (looking at the
    lane it joins, not at the ramp's end). Every step the Rust view is told the vehicles'
    positions (x along the road, shifted so the candidates sit where the scenario puts them)
    and speeds, and measures the episode into the same row as our own sweeps: eq. (5)
    headway violations at the candidate, collisions by highway-env's test, merge time.

Action Space
    No agent action: the CAV runs a confmerge policy (``run``, ``sweep``) or the data
    collection's behaviour policy (``collect``). The command of each step is an acceleration
    within eqs. (2)-(3) and a merge request.

Observation Space
    The policy sees the coordinator's view (every HDV's position and speed, observed
    arrivals), as in our env. highway-env's own observation is computed at reset only
    (nothing reads it).

Rewards
    None: the episode is measured (``EpisodeRow``), not rewarded.

Starting State
    Episode ``seed``'s starting state of our world for the scenario (``paper`` by default).

Episode End
    As in our world: a collision, a failed merge (past the last candidate), the merge record
    settled, or the time limit; data collection ends when every HDV has passed the last
    candidate.

Arguments
    ``scenario`` (a name of ``confmerge.scenarios()``) and keyword overrides of its config;
    ``frames_per_step``: highway-env simulation frames per step ``dt`` (1: highway-env
    integrates at ``dt``, its fastest setting; its default 15 Hz is neither a multiple of 10 Hz
    nor needed for these speeds); ``render_mode`` as highway-env's.

Speed: the scene steps highway-env's road as ``AbstractEnv._simulate`` does (every
vehicle's ``act`` and ``step``, then its collision test) without the observation and reward
nothing here reads; ``processes`` spreads episodes over processes (results do not depend on it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

from . import _checks, _confmerge
from ._binding import _config_json

try:
    import highway_env  # noqa: F401  (registers its environments)
    from highway_env.envs.merge_env import ConnectedLaneMergeGenericEnv
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle
except ImportError as error:  # pragma: no cover - the message is the point
    raise ImportError("confmerge.highway needs highway-env: pip install 'confmerge[highway]'") from error

#: x at which the merging section starts: far enough down the road for every platoon our
#: world draws to start on it (x >= 0).
MERGE_SECTION_X = 1000.0
#: Length of highway-env's converging (sine) part of the ramp, its default.
CONVERGE_LENGTH = 80.0
#: Merging lane beyond the last candidate: room for the lane change before the obstacle.
LANE_CHANGE_ROOM = 30.0
#: highway-env's speed limit on this road (MergeGenericEnv's lanes), m/s.
SPEED_LIMIT = 30.0
#: Speed no vehicle here reaches, m/s: the road after the merge runs this times the time limit,
#: so that no vehicle leaves it within an episode (past its end highway-env's vehicles lose
#: their lane, and with it their leader, and collide).
ROAD_SPEED_BOUND = 50.0
#: The highway lane the ramp joins (the right one of two) and the ramp's lanes in order.
HIGHWAY_LANE = ("b", "c", 1)
RAMP_LANES = (("j", "k", 0), ("k", "b", 0), ("b", "c", 2))


class RampCav(IDMVehicle):
    """The CAV as a highway-env vehicle: on the ramp it goes where confmerge integrates it
    (``follow``), after the merge decision highway-env's steering controller and IDM drive it
    into and along the lane it joins (``start_merge``)."""

    def __init__(self, road: Any, position: Any, heading: float = 0.0, speed: float = 0.0, **kwargs: Any) -> None:
        super().__init__(road, position, heading, speed, enable_lane_change=False, **kwargs)
        self.scene: RampMergeScene | None = None
        self.on_ramp = True
        self._path: tuple[float, float, float, float, float] | None = None
        self._elapsed = 0.0
        self._step_dt = 0.0

    def follow(self, p0: float, v0: float, accel: float, after: tuple[float, float], step_dt: float) -> None:
        """The step ahead on the ramp: from ``(p0, v0)`` under ``accel`` to ``after``."""
        self._path = (p0, v0, accel, after[0], after[1])
        self._elapsed = 0.0
        self._step_dt = step_dt

    def start_merge(self) -> None:
        """From now on highway-env drives: lane change into the highway lane, then its IDM."""
        self.on_ramp = False
        self.target_lane_index = HIGHWAY_LANE

    def act(self, action: Any = None) -> None:
        if self.on_ramp:
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        if self.crashed:
            return
        self.follow_road()
        steering = float(np.clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
        accel = float(np.clip(self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear), -self.ACC_MAX, self.ACC_MAX))
        Vehicle.act(self, {"steering": steering, "acceleration": accel})

    def step(self, dt: float) -> None:
        if not self.on_ramp:
            super().step(dt)
            return
        assert self._path is not None and self.scene is not None, "follow() before the step"
        p0, v0, accel, p1, v1 = self._path
        self._elapsed += dt
        if self._elapsed >= self._step_dt - 1e-9:
            p, v = p1, v1  # the end of the step: the bits the Rust view computed
        else:
            t = self._elapsed
            p, v = p0 + v0 * t + 0.5 * accel * t * t, v0 + accel * t
        self.scene.place_on_ramp(self, p, v)
        self.on_state_update()


class RampMergeScene(ConnectedLaneMergeGenericEnv):
    """highway-env's merge road with the CAV on the ramp (see the module's doc). Its
    connected-lane neighbour search (highway-env 1.12) lets a vehicle see its leader across the
    road's segment ends, one of which is the first candidate."""

    def __init__(self, scenario: str | None = "paper", frames_per_step: int = 1, render_mode: str | None = None, **overrides: Any) -> None:
        if int(frames_per_step) != frames_per_step or frames_per_step < 1:
            raise ValueError(f"frames_per_step must be a whole number >= 1, got {frames_per_step}")
        self.scenario_json = _config_json(overrides, scenario)
        self.scenario = json.loads(self.scenario_json)
        s = self.scenario
        if s["inflow_rate"] > 0:
            raise ValueError("the highway-env scene has no inflow: use a scenario with inflow_rate = 0")
        if s["hdv_speed_max"] > SPEED_LIMIT:
            raise ValueError(
                f"HDV speeds above the road's {SPEED_LIMIT} m/s limit: highway-env's IDM clips desired speeds to it"
            )
        self.dt = float(s["dt"])
        self.candidates = [s["first_candidate"] + l * s["candidate_spacing"] for l in range(s["num_candidates"])]
        #: x of a position p of our world.
        self.offset = MERGE_SECTION_X - self.candidates[0]
        span = self.candidates[-1] - self.candidates[0]
        self._seed = 0
        self.cav: RampCav | None = None
        self.platoon: list[IDMVehicle] = []
        config = {
            "lanes_count": 2,
            "vehicles_count": 0,
            "before_merge_length": MERGE_SECTION_X - CONVERGE_LENGTH,
            "converge_merge_length": CONVERGE_LENGTH,
            "parallel_merge_length": span + LANE_CHANGE_ROOM,
            "after_merge_length": max(150.0, ROAD_SPEED_BOUND * float(s["time_limit"])),
            "policy_frequency": 1.0 / self.dt,
            "simulation_frequency": int(frames_per_step) / self.dt,
            "observation": {"type": "Kinematics", "vehicles_count": 1},
            "screen_width": 1200,
            "screen_height": 200,
            "scaling": 4.0,
            "centering_position": [0.5, 0.5],
        }
        super().__init__(config=config, render_mode=render_mode)
        self.frames = int(frames_per_step)

    def start(self, seed: int) -> tuple[tuple[float, float], list[float], list[float]]:
        """Starts episode ``seed``: road, CAV and platoon; returns the CAV's (position, speed)
        and the platoon's positions and speeds in our world's coordinates."""
        self._seed = int(seed)
        self.reset(seed=int(seed))
        return self._cav_state(), self.hdv_positions(), self.hdv_speeds()

    def _make_vehicles(self) -> None:
        road = self.road
        cav_p, cav_v, hdv_p, hdv_v = _confmerge.starting_state(self.scenario_json, self._seed)
        if min(hdv_p) + self.offset < 0:
            raise ValueError(f"seed {self._seed}: the platoon starts {-(min(hdv_p) + self.offset):.0f} m before the road")
        lane = road.network.get_lane(("a", "b", 1))
        self.platoon = []
        for p, v in zip(hdv_p, hdv_v):
            vehicle = IDMVehicle(road, lane.position(p + self.offset, 0.0), speed=v, target_lane_index=("a", "b", 1), enable_lane_change=False)
            vehicle.randomize_behavior()
            road.vehicles.append(vehicle)
            self.platoon.append(vehicle)
        # Once merged it follows highway-env's IDM at the road's speed limit (our world's CAV
        # desires min(v_max, 30 m/s): the same 30 on the paper's numbers).
        speed_limit = road.network.get_lane(HIGHWAY_LANE).speed_limit
        cav = RampCav(road, np.zeros(2), speed=cav_v, target_speed=min(speed_limit, self.scenario["cav_v_max"]))
        cav.scene = self
        cav.color = (50, 200, 0)  # highway-env's ego green in its renderings
        self.place_on_ramp(cav, cav_p, cav_v)
        road.vehicles.append(cav)
        self.vehicle = cav
        self.cav = cav

    def place_on_ramp(self, vehicle: Vehicle, p: float, v: float) -> None:
        """Puts ``vehicle`` on the ramp's centre line at position ``p`` of our world, speed ``v``."""
        x = p + self.offset
        ends = (MERGE_SECTION_X - CONVERGE_LENGTH, MERGE_SECTION_X)
        index = RAMP_LANES[0] if x < ends[0] else RAMP_LANES[1] if x < ends[1] else RAMP_LANES[2]
        lane = self.road.network.get_lane(index)
        start = 0.0 if index == RAMP_LANES[0] else ends[0] if index == RAMP_LANES[1] else ends[1]
        s = x - start
        vehicle.position = np.asarray(lane.position(s, 0.0), dtype=float)
        vehicle.heading = float(lane.heading_at(s))
        vehicle.speed = float(v)
        vehicle.lane_index = index
        vehicle.lane = lane
        vehicle.target_lane_index = index

    def simulate_step(self) -> None:
        """One step ``dt``: highway-env's ``_simulate`` without observation and reward."""
        sim_dt = self.dt / self.frames
        for _ in range(self.frames):
            self.road.act()
            self.road.step(sim_dt)
            self.steps += 1
        self.time += self.dt

    def _cav_state(self) -> tuple[float, float]:
        cav = self.cav
        return float(cav.position[0] - self.offset), float(cav.speed * math.cos(cav.heading))

    def hdv_positions(self) -> list[float]:
        return [float(v.position[0] - self.offset) for v in self.platoon]

    def hdv_speeds(self) -> list[float]:
        return [float(v.speed) for v in self.platoon]

    def collision(self) -> bool:
        """highway-env's own test: a crashed CAV or HDV."""
        return bool(self.cav.crashed or any(v.crashed for v in self.platoon))

    def episode(
        self,
        policy: str = "conformal",
        eps: float = 0.1,
        seed: int = 0,
        model_dir: str | None = None,
        params: dict[str, float] | None = None,
        shift: bool = False,
    ) -> Any:
        """Starts episode ``seed`` and returns ``policy``'s ``ExternalEpisode`` on it (see
        ``run``), for ``drive`` or a loop of one's own."""
        tools = _confmerge.Tools(model_dir, self.scenario_json, bool(shift))
        return _started(self, tools, policy, eps, params, seed)

    def drive(self, episode: Any, frames: list | None = None) -> Any:
        """Runs ``episode`` (a ``confmerge._confmerge.ExternalEpisode`` started from this
        scene's state) to its end; with ``frames`` (a list), appends ``render()`` of every step."""
        cav = self.cav
        while not episode.done:
            accel, _merge, after = episode.command()
            if cav.on_ramp:
                p0, v0, lane = episode.cav
                if lane == "exited":
                    # Past the last candidate without merging (data collection goes on until
                    # the HDVs have passed): our world's CAV leaves the scene, so does this one.
                    self.road.vehicles.remove(cav)
                    cav.on_ramp = False
                else:
                    cav.follow(p0, v0, accel, after, self.dt)
            self.simulate_step()
            merged, _failed, _collision, _settled = episode.advance(
                self._cav_state(), self.hdv_positions(), self.hdv_speeds(), self.collision()
            )
            if merged:
                cav.start_merge()
            if frames is not None:
                frames.append(self.render())
        return episode


def run(
    policy: str = "conformal",
    eps: float = 0.1,
    seed: int = 0,
    model_dir: str | None = None,
    params: dict[str, float] | None = None,
    scenario: str = "paper",
    shift: bool = False,
    scene: RampMergeScene | None = None,
    frames_per_step: int = 1,
    **config: Any,
) -> dict[str, Any]:
    """One episode of ``policy`` in highway-env on episode seed ``seed``; its row as a dict
    (the fields of our sweeps' rows). ``model_dir`` names a model and calibration (by default
    the reference ones of ``paper``); ``shift=True`` deploys ones made elsewhere. ``scene``
    reuses a scene (its scenario then rules; ``scenario``, ``frames_per_step`` and ``config``
    build one otherwise)."""
    scene = scene or RampMergeScene(scenario, frames_per_step, **config)
    episode = scene.drive(scene.episode(policy, eps, seed, model_dir, params, shift))
    row = episode.row()
    return {k: (v[0] if isinstance(v, list) else v.item()) for k, v in row.items()}


def _started(scene: RampMergeScene, tools: Any, policy: str, eps: float, params: dict[str, float] | None, seed: int) -> Any:
    cav, hdv_p, hdv_v = scene.start(seed)
    return tools.external_episode(policy, float(eps), list((params or {}).items()), int(seed), cav, hdv_p, hdv_v)


def _sweep_chunk(job: tuple) -> list[str]:
    """A worker's share of a sweep: CSV rows of one cell's seeds, ``(policy, eps, seeds)``, run
    one after another by one policy, as our sweep's workers do (a policy that learns across
    episodes gets its whole cell, in seed order)."""
    (model_dir, scenario, shift, config, frames, (policy, eps, seeds)) = job
    scene = RampMergeScene(scenario, frames, **config)
    tools = _confmerge.Tools(model_dir, scene.scenario_json, bool(shift))
    rows = []
    episode = None
    for seed in seeds:
        cav, hdv_p, hdv_v = scene.start(seed)
        if episode is None:
            episode = tools.external_episode(policy, eps, [], int(seed), cav, hdv_p, hdv_v)
        else:
            episode.next_episode(int(seed), cav, hdv_p, hdv_v)
        scene.drive(episode)
        rows.append(episode.row_csv())
    return rows


def _collect_chunk(job: tuple) -> list[tuple[int, str]]:
    (scenario, config, frames, seeds) = job
    scene = RampMergeScene(scenario, frames, **config)
    out = []
    for seed in seeds:
        cav, hdv_p, hdv_v = scene.start(seed)
        episode = _confmerge.ExternalEpisode.behaviour(scene.scenario_json, int(seed), cav, hdv_p, hdv_v)
        scene.drive(episode)
        data = _confmerge.RecordedData(scene.scenario_json)
        data.add(episode)
        out.append((seed, data.to_json()))
    return out


def _map(function: Any, jobs: list, processes: int) -> list:
    """``function`` over ``jobs`` in order, in ``processes`` processes (1: here). Forked where
    the system forks (Linux: a calling script needs no ``__main__`` guard); spawned elsewhere,
    where it does, as for any ``multiprocessing`` pool."""
    # Never more workers than jobs, nor than the machine has cores.
    processes = min(processes, len(jobs), os.cpu_count() or 1)
    if processes <= 1:
        return [function(j) for j in jobs]
    import multiprocessing

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with multiprocessing.get_context(method).Pool(processes) as pool:
        return pool.map(function, jobs)


def _chunks(items: list, parts: int) -> list[list]:
    parts = max(1, min(parts, len(items)))
    return [items[i::parts] for i in range(parts)]


def sweep(
    policies: list[str],
    eps: list[float] = (0.1,),
    seeds: Any = 300,
    model_dir: str | None = None,
    scenario: str = "paper",
    shift: bool = False,
    processes: int = 1,
    frames_per_step: int = 1,
    **config: Any,
) -> Any:
    """Every policy x eps x seed in highway-env (seeds: a count, from ``SWEEP_SEED_BASE`` as
    our sweeps, or a list); returns a ``confmerge._confmerge.EpisodeTable`` (``columns()``,
    ``write(out)``). Rows are in (policy, eps, seed) order whatever ``processes``."""
    policies = _checks.names("policies", policies)
    eps = _checks.probabilities("eps", eps)
    for what, values in (("policy", policies), ("eps", eps)):
        if len(set(values)) != len(values):
            raise ValueError(f"a {what} is given twice: {values}")
    seed_list = _checks.seeds("seeds", seeds, _confmerge.SWEEP_SEED_BASE)
    processes = _checks.count("processes", processes, 1)
    frames_per_step = _checks.count("frames_per_step", frames_per_step, 1)
    shift = _checks.flag("shift", shift)
    # Bad names, files and scenarios fail here, not in a worker.
    tools = _confmerge.Tools(model_dir, RampMergeScene(scenario, frames_per_step, **config).scenario_json, bool(shift))
    for name in policies:
        if tools.privileged(name, 0.1):
            raise ValueError(f"policy {name!r} reads our world's hidden state and cannot run in highway-env")
    cells = [(p, float(e) if _uses_eps(p) else float("nan")) for p in policies for e in (eps if _uses_eps(p) else eps[:1])]
    # A cell whose policy learns across episodes runs whole and in seed order; the others are
    # cut in contiguous parts, one per process. Either way the rows do not depend on `processes`.
    units = []
    for policy, e in cells if seed_list else []:
        learns = tools.learns(policy, e if not math.isnan(e) else 0.1)
        parts = 1 if learns else max(1, min(processes, len(seed_list)))
        size = -(-len(seed_list) // parts)
        units.extend((policy, e, seed_list[i : i + size]) for i in range(0, len(seed_list), size))
    work = [(model_dir, scenario, shift, config, frames_per_step, unit) for unit in units]
    table = _confmerge.EpisodeTable(_config_json(config, scenario))
    for rows in _map(_sweep_chunk, work, processes):
        for csv in rows:
            table.add_csv(csv)
    return table


def _uses_eps(policy: str) -> bool:
    return any(p[0] == policy and p[2] for p in _confmerge.policies())


def collect(seeds: list[int], path: str, scenario: str = "paper", processes: int = 1, frames_per_step: int = 1, **config: Any) -> int:
    """Records the data-collection episodes ``seeds`` in highway-env (its drivers under our
    behaviour policy's CAV; a list of seeds, or a count ``n`` for seeds ``0..n``) and writes
    them as a data set file ``path`` for ``confmerge coverage --dataset``; returns the number of
    HDV trajectories."""
    seeds = _checks.seeds("seeds", seeds, 0)
    processes = _checks.count("processes", processes, 1)
    frames_per_step = _checks.count("frames_per_step", frames_per_step, 1)
    work = [(scenario, config, frames_per_step, part) for part in _chunks(seeds, processes)]
    recorded = sorted((s, d) for part in _map(_collect_chunk, work, processes) for s, d in part)
    data = _confmerge.RecordedData(_config_json(config, scenario))
    for _, part in recorded:
        data.extend_json(part)
    data.save(str(path))
    return len(data)


#: The closed-loop sweeps of the study (``scripts/highway-study``): folder, world, model.
STUDY_SWEEPS = (
    ("ours", "ours", "paper (ours)"),
    ("highway-env", "highway-env", "highway-env"),
    ("highway-env-paper-model", "highway-env", "paper (ours): shift"),
    ("ours-highway-model", "ours", "highway-env: shift"),
)


#: The columns of a sweep's ``summary.csv`` that ``report`` shows.
REPORT_COLUMNS = (
    "success_rate",
    "violation_rate",
    "violation_lo",
    "violation_hi",
    "collision_rate",
    "collision_lo",
    "collision_hi",
    "mean_merge_time",
)


def _summary_numbers(row: dict[str, Any], path: str, line: int) -> dict[str, Any]:
    """A ``summary.csv`` row with ``REPORT_COLUMNS`` as floats; a missing column or a cell that is
    not a number is a ``ValueError`` naming the file, line and column."""
    out: dict[str, Any] = {"episodes": row.get("episodes") or ""}
    for key in REPORT_COLUMNS:
        cell = row.get(key)
        if cell is None:
            raise ValueError(f"{path}: no column {key!r} (not a confmerge summary.csv?)")
        try:
            out[key] = float(cell)
        except ValueError:
            raise ValueError(f"{path}:{line}: {key} is not a number: {cell!r}") from None
    if not row.get("policy"):
        raise ValueError(f"{path}:{line}: no policy")
    return out


def report(out: str) -> str:
    """The study's tables side by side (``highway.md`` in ``out``): the open-loop tables the
    Rust study wrote and the closed-loop summaries of ``STUDY_SWEEPS``."""
    import csv

    if not os.path.isdir(out):
        raise FileNotFoundError(f"{out}: no such folder (the study's output, made by scripts/highway-study)")
    parts = ["# highway-env beside our world\n", "Made by `scripts/highway-study` (see docs/highway-env.md).\n"]
    for label, title in (("highway", "Open loop in highway-env's data"), ("paper", "Open loop in our world's data")):
        path = os.path.join(out, f"{label}_open_loop.md")
        if os.path.exists(path):
            with open(path) as f:
                parts.append(f"## {title}\n\n{f.read().strip()}\n")
    rows = []
    for folder, world, model in STUDY_SWEEPS:
        path = os.path.join(out, folder, "summary.csv")
        if not os.path.exists(path):
            continue
        with open(path, newline="") as f:
            for line, r in enumerate(csv.DictReader(f), start=2):
                rows.append((r.get("policy") or "", world, model, _summary_numbers(r, path, line)))
    if rows:
        lines = [
            "## Closed loop\n",
            "| policy | world | model and calibration | episodes | success | violation (95% CI) | collision (95% CI) | merge time s, successful |",
            "|---|---|---|---|---|---|---|---|",
        ]
        order = {name: i for i, (_, _, name) in enumerate(STUDY_SWEEPS)}
        for policy, world, model, r in sorted(rows, key=lambda x: (x[0], order[x[2]])):
            f = r.__getitem__
            lines.append(
                f"| {policy} | {world} | {model} | {r['episodes']} | {f('success_rate'):.3f} "
                f"| {f('violation_rate'):.3f} [{f('violation_lo'):.3f}, {f('violation_hi'):.3f}] "
                f"| {f('collision_rate'):.3f} [{f('collision_lo'):.3f}, {f('collision_hi'):.3f}] | {f('mean_merge_time'):.2f} |"
            )
        parts.append("\n".join(lines) + "\n")
    text = "\n".join(parts)
    path = os.path.join(out, "highway.md")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m confmerge.highway", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="record data-collection episodes as a data set file")
    c.add_argument("--out", required=True, help="data set file to write (JSON)")
    c.add_argument("--episodes", type=int, default=600)
    c.add_argument("--first-seed", type=int, default=0)
    s = sub.add_parser("sweep", help="closed-loop sweep in highway-env; writes episodes.csv, summary.md, ...")
    s.add_argument("--out", required=True)
    s.add_argument("--policies", default="conformal,naive,gaussian,adaptive,gap-acceptance")
    s.add_argument("--eps", type=float, default=0.1)
    s.add_argument("--seeds", type=int, default=300)
    s.add_argument("--model-dir", default=None, help="model.json + calibration.bin (default: the embedded paper ones)")
    s.add_argument("--shift", action="store_true", help="deploy a model made for another scenario or simulator")
    s.add_argument("--note", default=None)
    r = sub.add_parser("report", help="the study's tables side by side -> OUT/highway.md")
    r.add_argument("--out", required=True)
    for p in (c, s):
        p.add_argument("--scenario", default="paper")
        p.add_argument("--processes", type=int, default=os.cpu_count() or 1)
        p.add_argument("--frames-per-step", type=int, default=1)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.command == "report":
        print(report(args.out))
    elif args.command == "collect":
        n = collect(range(args.first_seed, args.first_seed + args.episodes), args.out, args.scenario, args.processes, args.frames_per_step)
        print(f"highway-env: {args.episodes} episodes, {n} HDV trajectories -> {args.out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    else:
        table = sweep(args.policies.split(","), [args.eps], args.seeds, args.model_dir, args.scenario, args.shift, args.processes, args.frames_per_step)
        markdown = table.write(args.out, args.note)
        print(markdown)
        print(f"highway-env: {len(table)} episodes in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
