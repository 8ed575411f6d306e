"""Your own agent on the benchmark: ``evaluate`` runs it on the reference's episode seeds and
measures it with the harness's own Rust code; ``summary`` and ``compare`` put its rows beside
the reference policies' with the intervals and paired tests of ``results/summary.md``.

    import numpy as np, confmerge
    agent = lambda obs: np.array([0.2, 1.0])           # one observation -> one action
    table = confmerge.evaluate(agent, seeds=200, name="always-merge")
    print(confmerge.compare(table, baseline="conformal", format="markdown"))

Agents, told apart by what they have (checked in this order):

- ``predict(obs, deterministic=True)`` (Stable-Baselines3): called with a batch of
  observations ``(n, rows, features)`` (``(n, rows * features)`` with ``flat_observation``),
  returns ``(actions, state)`` with actions ``(n, 2)``;
- ``reset(env)`` and ``act(env)`` (like ``confmerge.Policy``, the coordinator's view): told of
  each new episode with ``reset(env)``, asked ``act(env)`` every step, where ``env`` is a
  ``RampMergeEnv`` on the episode (what ``confmerge.Policy.act`` reads); its episodes run one
  after another, since it may keep state;
- a callable: ``agent(obs) -> action`` for one observation, or for a batch when it has
  ``batched = True`` (or ``evaluate(..., batched=True)``).

The rows are those of ``confmerge.sweep``: every field of the Rust ``EpisodeRow``, the same
episode seeds (``seeds=n`` runs ``SWEEP_SEED_BASE + i``), every column measured by the same Rust
code (``confmerge_bench::AgentEpisode``). The columns a policy reports of itself
(``infeasible_steps``, ``decision_*``, ``bounds_monotone``) are the shield's planner's behind a
shield and empty (0, ``True``) for an agent alone. ``missed_candidates`` counts candidates a
command headed for and crossed without merging: an agent's own actions name no candidate, the
actions of a ``confmerge.Policy`` do (the env keeps the command beside the action it encodes,
``MergeEnv::encode_command``, so an agent that passes them on drives the policy's episode bit
for bit).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, Callable

import numpy as np

from . import _checks, _confmerge
from ._binding import SWEEP_SEED_BASE, _config_json
from .envs import RampMergeEnv
from .policy import _tools
from .sweeps import sweep

__all__ = ["AgentError", "compare", "evaluate", "summary"]


class AgentError(RuntimeError):
    """The agent raised: the message names the episode seed and step; the agent's own
    exception is the ``__cause__``."""


#: Most episodes one evaluation runs (``confmerge_bench::MAX_SEEDS``, the sweep's limit per cell).
MAX_SEEDS = _checks.MAX_SEEDS


def _kind(agent: Any, batched: bool | None) -> str:
    if hasattr(agent, "predict"):
        return "predict"
    if hasattr(agent, "reset") and hasattr(agent, "act"):
        return "policy"
    if callable(agent):
        return "batched" if (batched if batched is not None else getattr(agent, "batched", False)) else "single"
    raise TypeError(
        f"an agent is a callable, an object with predict(obs, deterministic=True) or one with reset(env) and act(env); got {type(agent).__name__}"
    )


class _Progress:
    """A one-line progress count on stderr (shown for long runs on a terminal, or when asked)."""

    def __init__(self, total: int, show: bool | None) -> None:
        self.total, self.done, self.start = total, 0, time.perf_counter()
        self.show = show if show is not None else (total >= 1000 and sys.stderr.isatty())

    def add(self, n: int) -> None:
        self.done += n
        if self.show and n:
            rate = self.done / max(time.perf_counter() - self.start, 1e-9)
            sys.stderr.write(f"\rconfmerge.evaluate: {self.done}/{self.total} episodes ({rate:.0f}/s)")
            sys.stderr.flush()

    def close(self) -> None:
        if self.show:
            sys.stderr.write("\n")


def _actions(raw: Any, n: int, where: Callable[[], str]) -> np.ndarray:
    """A batch of ``n`` actions, ``(n, 2)`` float64."""
    try:
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the agent returned {type(raw).__name__}, not numbers, {where()}") from e
    if a.shape != (n, 2):
        raise ValueError(f"the agent returned actions of shape {a.shape} {where()}: expected ({n}, 2)")
    return np.ascontiguousarray(a)


def _action(raw: Any, where: Callable[[], str]) -> np.ndarray:
    """One action, ``(2,)`` float64."""
    try:
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the agent returned {type(raw).__name__}, not numbers, {where()}") from e
    if a.shape != (2,):
        raise ValueError(f"the agent returned an action of shape {a.shape} {where()}: expected (2,)")
    return a


def _run(agent: Any, kind: str, tools: Any, label: str, eps: float, seeds: list[int], setup: dict[str, Any], progress: _Progress) -> Any:
    """One chunk of episodes; returns its ``EpisodeTable``. ``tools`` (the model, calibration and
    scenario) are needed only behind a shield."""
    num_envs = 1 if kind == "policy" else setup["num_envs"]
    ev = _confmerge.Evaluation(
        setup["config_json"], label, eps, seeds, num_envs, setup["observation"], setup["clip_actions"], tools, setup["shield"]
    )
    flat = setup["flat_observation"]
    envs = [RampMergeEnv._around(e, setup) for e in ev.envs()] if kind == "policy" else []

    def where(slot: int) -> str:
        seed, step = ev.position(slot)
        return f"at episode seed {seed}, step {step}"

    started = ev.begin()
    while True:
        active = ev.active()
        if not active:
            break
        current = active[0]
        try:
            if kind == "policy":
                for i in started:
                    current = i
                    agent.reset(envs[i])
                actions = []
                for i in active:
                    current = i
                    actions.append(agent.act(envs[i]))
                raw: Any = actions
            else:
                obs = ev.observations()
                if flat:
                    obs = obs.reshape(len(active), -1)
                if kind == "single":
                    raw = []
                    for k, i in enumerate(active):
                        current = i
                        raw.append(agent(obs[k]))
                else:
                    raw = agent.predict(obs, deterministic=True)[0] if kind == "predict" else agent(obs)
        except Exception as e:  # the agent's own failure, with where it happened
            batch = "" if kind in ("single", "policy") else f"; the batch of {len(active)} running episodes starts there"
            raise AgentError(f"the agent raised {type(e).__name__}: {e} ({where(current)}{batch})") from e
        if kind in ("single", "policy"):
            raw = [_action(a, lambda: where(i)) for a, i in zip(raw, active)]
        done_before = ev.finished
        started = ev.step(_actions(raw, len(active), lambda: where(active[0]) + f" ({len(active)} running episodes)"))
        progress.add(ev.finished - done_before)
    return ev.table()


def evaluate(
    agent: Any,
    scenario: str | None = None,
    seeds: Any = 1000,
    *,
    name: str | None = None,
    shield: str | None = None,
    eps: float | None = None,
    batched: bool | None = None,
    num_envs: int = 64,
    observation: str = "raw",
    flat_observation: bool = False,
    clip_actions: bool = True,
    model_dir: str | None = None,
    shift: bool = False,
    predictor: Any = None,
    calibration: Any = None,
    progress: bool | None = None,
    cache_dir: str | None = None,
    chunk_size: int = 1000,
    executor: str = "local",
    ray_options: dict[str, Any] | None = None,
    **config: Any,
) -> dict[str, np.ndarray]:
    """Runs ``agent`` (see the module doc for the three kinds) on episode ``seeds`` of
    ``scenario`` (with ``config`` fields over it) and returns the episode table of
    ``confmerge.sweep``: a dict of numpy arrays, one per field of the Rust ``EpisodeRow``, in seed
    order, ``policy`` = ``name`` (default: the agent's ``name`` attribute, else its class name).

    ``shield``: a bound name (``"conformal"``, ...) puts the agent behind the conformal safety
    shield at miscoverage ``eps`` (default 0.1; recorded in the ``eps`` column, NaN without a
    shield unless ``eps`` is given). The env options ``observation``, ``flat_observation`` and
    ``clip_actions`` (on by default: actions are clipped into the action space; off, an action
    outside it is an error) are those of ``RampMergeEnv``. ``num_envs`` episodes run side by side
    for a batched agent. ``model_dir`` / ``shift``, or ``predictor`` / ``calibration``, as in
    ``make_policy`` (the shield's model).

    ``cache_dir``: each finished chunk of ``chunk_size`` episodes is saved there (with a checksum)
    and reused by a rerun with the same name, seeds and setup: an interrupted evaluation resumes.
    The agent is opaque to the cache: a changed agent needs another ``name`` or folder.
    ``executor="ray"`` runs the chunks as Ray tasks with the same table value for value; the
    agent is pickled to the workers (cloudpickle: an agent whose class lives in a module the
    workers cannot import needs Ray's ``runtime_env``); ``ray_options``: ``num_cpus``,
    ``max_retries``.

    Errors: an agent that raises gives ``AgentError`` naming the episode seed and step; a NaN,
    wrong-shaped or (strict) out-of-range action a ``ValueError`` naming them too."""
    kind = _kind(agent, batched)
    seed_list = _checks.seeds("seeds", seeds, SWEEP_SEED_BASE)
    label = str(name if name is not None else getattr(agent, "name", None) or type(agent).__name__)
    if shield is not None and eps is None:
        eps = 0.1
    eps_value = float("nan") if eps is None else float(eps)
    if executor == "ray" and predictor is not None:
        raise ValueError("predictor= runs on the local executor")
    if predictor is not None and shield is None:
        raise ValueError("predictor= is the shield's predictor: give shield= too (an agent alone predicts nothing of ours)")
    num_envs = _checks.count("num_envs", num_envs, 1, _confmerge.MAX_VEC_ENVS)
    chunk_size = _checks.count("chunk_size", chunk_size, 1)
    if executor not in ("local", "ray"):
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}")
    setup = {
        "config_json": _config_json(config, scenario),
        "scenario": scenario,
        "config": dict(config),
        "num_envs": int(num_envs),
        "observation": str(observation),
        "flat_observation": _checks.flag("flat_observation", flat_observation),
        "clip_actions": _checks.flag("clip_actions", clip_actions),
        "shield": None if shield is None else str(shield),
    }
    # The model and calibration only where they are used: by a shield (whose predictor may be
    # the user's). The cache is keyed on the scenario, the code and the setup, and on the
    # shield's tools where there is one.
    tools = _tools(model_dir, config, scenario, shift, predictor, calibration) if shield is not None else None
    learns = tools is not None and tools.shield(str(shield), float(eps_value)).learns
    if learns:
        # A shield whose bound learns across episodes (adaptive) runs them in seed order on one
        # shield, as the sweep runs such a policy's cell: one env, one chunk.
        if executor == "ray":
            raise ValueError(f"a shield of bound {shield!r} learns across episodes: its episodes run in order, locally")
        setup["num_envs"], chunk_size = 1, max(len(seed_list), 1)
    if cache_dir is not None and predictor is not None:
        from .predictors import identity

        if identity(predictor) is None:
            raise ValueError("a Python predictor is cached under its `identity` attribute (a version, a weights hash): give it one, or leave out cache_dir")
    # Checks the name, the shield and the options before any episode runs (an empty chunk).
    _run(agent, kind, tools, label, eps_value, [], setup, _Progress(0, False))
    chunks = [seed_list[i : i + int(chunk_size)] for i in range(0, len(seed_list), int(chunk_size))]
    fingerprint = ""
    if cache_dir is not None:
        from .predictors import identity

        what = json.dumps([label, kind, eps_value, setup["shield"], setup["observation"], setup["flat_observation"], setup["clip_actions"]])
        if tools is not None:  # the shield's model and calibration, or the user's predictor
            fingerprint = tools.agent_fingerprint(what + json.dumps(identity(predictor) if predictor is not None else None))
        else:
            fingerprint = _confmerge.agent_fingerprint_for_config(setup["config_json"], what)
    bar = _Progress(len(seed_list), progress)
    parts: list[Any] = [None] * len(chunks)
    for j, chunk in enumerate(chunks):
        part = _confmerge.EpisodeTable(setup["config_json"])
        if cache_dir is not None and part.load_cached(str(cache_dir), fingerprint, label, eps_value, chunk):
            parts[j] = part
            bar.add(len(chunk))
    todo = [j for j, part in enumerate(parts) if part is None]

    def finished(j: int, part: Any) -> None:
        # Saved as soon as it is done: an interrupted evaluation keeps every finished chunk.
        if cache_dir is not None:
            part.save_cached(str(cache_dir), fingerprint)
        parts[j] = part

    if executor == "ray":
        from . import distributed

        for j, part in distributed.evaluate_chunks(_run_quietly, agent, kind, label, eps_value, [chunks[j] for j in todo], setup, model_dir, shift, **(ray_options or {})):
            finished(todo[j], part)
            bar.add(len(chunks[todo[j]]))
    else:
        for j in todo:
            finished(j, _run(agent, kind, tools, label, eps_value, chunks[j], setup, bar))
    bar.close()
    table = _confmerge.EpisodeTable(setup["config_json"])
    for part in parts:
        table.extend(part)
    return _columns(table)


def _run_quietly(agent: Any, kind: str, tools: Any, label: str, eps: float, seeds: list[int], setup: dict[str, Any]) -> Any:
    """``_run`` without a progress bar: a Ray task's chunk."""
    return _run(agent, kind, tools, label, eps, seeds, setup, _Progress(0, False))


def _columns(table: Any) -> dict[str, np.ndarray]:
    return {name: np.asarray(column) for name, column in table.columns().items()}


def _table(table: dict[str, Any], tools_config: str) -> Any:
    """A Python episode table (``evaluate``'s or ``sweep``'s, or a DataFrame of one) as the Rust
    ``EpisodeTable`` (through CSV: a missing or mistyped column is a ``ValueError`` naming it)."""
    import csv
    import io

    columns = {str(k): list(np.asarray(v).tolist()) for k, v in dict(table).items()}
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise ValueError(f"the table's columns differ in length: {sorted(lengths)}")
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    cell = lambda v: ("true" if v else "false") if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)  # noqa: E731
    for row in zip(*columns.values()):
        writer.writerow([cell(v) for v in row])
    out = _confmerge.EpisodeTable(tools_config)
    if columns and lengths != {0}:
        out.add_csv(text.getvalue())
    return out


def _output(columns: dict[str, Any], markdown: Callable[[], str], format: str) -> Any:
    if format == "columns":
        return {name: np.asarray(column) for name, column in columns.items()}
    if format == "markdown":
        return markdown()
    if format == "dataframe":
        import pandas

        return pandas.DataFrame({name: np.asarray(column) for name, column in columns.items()})
    raise ValueError(f"format must be 'columns', 'markdown' or 'dataframe', got {format!r}")


def summary(table: dict[str, Any], scenario: str | None = None, format: str = "columns", **config: Any) -> Any:
    """The summary row of each (policy, eps) cell of ``table`` (rates with Wilson intervals,
    headway quantiles, merge times with bootstrap intervals, ...): the Rust ``summary_rows`` that
    writes ``results/summary.csv``, under ``scenario``'s delta and time limit. ``format``:
    ``"columns"`` (dict of numpy arrays), ``"markdown"`` (the layout of ``results/summary.md``)
    or ``"dataframe"`` (pandas)."""
    rust = _table(table, _config_json(config, scenario))
    return _output(rust.summary(), rust.markdown, format)


def compare(
    table: dict[str, Any],
    baseline: str = "conformal",
    eps: float = 0.1,
    scenario: str | None = None,
    model_dir: str | None = None,
    shift: bool = False,
    reference: dict[str, Any] | None = None,
    format: str = "columns",
    **config: Any,
) -> Any:
    """Each cell of ``table`` against policy ``baseline`` of the registry (at ``eps`` if it uses
    one) on the seeds of ``table``: the mean merge-time difference over the seeds both merged on
    and the violation-rate difference, each with its paired-bootstrap 95% interval, the
    discordant seeds and the exact McNemar p (the Rust ``paired`` of ``results/paired.csv``).
    The baseline is run with ``sweep`` unless its rows are given as ``reference``. ``format`` as
    in ``summary``; ``"markdown"`` gives the baseline's and the table's summary rows, then the
    paired rows, as ``results/summary.md`` lays them out."""
    _checks.text("baseline", baseline)
    config_json = _config_json(config, scenario)
    if reference is None:
        seeds = list(dict.fromkeys(int(s) for s in np.asarray(table["seed"], dtype=np.uint64).tolist()))
        reference = sweep([baseline], [eps], seeds=seeds, model_dir=model_dir, scenario=scenario, shift=shift, **config)
    rust = _table(table, config_json)
    base = _table(reference, config_json)
    return _output(rust.compare(base), lambda: rust.markdown(base), format)
