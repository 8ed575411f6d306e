"""Predictors of one's own (``confmerge.predictors``): calibrated by the harness's split-conformal
code, measured open loop, and driving the registry's planners in closed loop; checked bit for bit
against the Rust predictors they copy."""

from __future__ import annotations

import numpy as np
import pytest

import confmerge


class PythonConstantVelocity:
    """The Rust constant-velocity predictor, written again in numpy."""

    name = "cv-python"

    def __init__(self, scenario: str | None = None) -> None:
        cfg = confmerge.default_config(scenario)
        self.candidates = np.array([cfg["first_candidate"] + l * cfg["candidate_spacing"] for l in range(cfg["num_candidates"])])
        self.calls = 0

    def stream(self):
        return self

    def reset(self, num_hdvs):
        pass

    def step(self, obs):
        self.calls += 1
        position, speed = obs[:, 2:3], obs[:, 3:4]
        return np.maximum((self.candidates[None, :] - position) / np.maximum(speed, 0.1), 0.0)


class WrappedLstm:
    """A Python predictor that calls the shipped LSTM (one Rust stream per episode)."""

    name = "lstm-wrapped"

    def stream(self):
        return confmerge.ReferenceStream()


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind == "f":
        return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))
    return a.shape == b.shape and bool(np.all(a == b))


def test_candidates_of_the_python_copy_are_the_scenarios():
    cfg = confmerge.default_config()
    assert "first_candidate" in cfg and "candidate_spacing" in cfg


def test_a_python_constant_velocity_predictor_is_the_rust_one_bit_for_bit():
    py_cv = PythonConstantVelocity()
    cal_py = confmerge.calibrate(py_cv, episodes=120)
    cal_rust = confmerge.calibrate("constant-velocity", episodes=120)
    assert cal_py.trajectories == cal_rust.trajectories == 120 and cal_py.checksum == cal_rust.checksum
    for eps in (0.1, 0.05):
        cov_py = confmerge.open_loop_coverage(py_cv, cal_py, eps=eps, episodes=60)
        cov_rust = confmerge.open_loop_coverage("constant-velocity", cal_rust, eps=eps, episodes=60)
        assert cov_py == cov_rust and cov_py["cells"] > 1000
        assert cov_py["coverage"] >= 1 - eps - 0.05
    rows_py = confmerge.sweep(["conformal", "gaussian"], [0.1], seeds=12, predictor=py_cv, calibration=cal_py)
    rows_rust = confmerge.sweep(["conformal", "gaussian"], [0.1], seeds=12, predictor="constant-velocity", calibration=cal_rust)
    assert all(same(rows_py[k], rows_rust[k]) for k in rows_py)
    assert py_cv.calls > 1000
    # The same predictor behind make_policy and evaluate's shield.
    policy = confmerge.make_policy("conformal", predictor=py_cv, calibration=cal_py)
    assert policy.name == "conformal"
    agent = lambda obs: np.array([1.0, 1.0])  # noqa: E731
    a = confmerge.evaluate(agent, seeds=4, name="a", shield="conformal", predictor=py_cv, calibration=cal_py)
    b = confmerge.evaluate(agent, seeds=4, name="a", shield="conformal", predictor="constant-velocity", calibration=cal_rust)
    assert all(same(a[k], b[k]) for k in a)


def test_a_python_wrapper_of_the_shipped_lstm_reproduces_the_reference_rows():
    reference = confmerge.Calibration.reference()
    rows = confmerge.sweep(["conformal", "adaptive"], [0.1], seeds=8, predictor=WrappedLstm(), calibration=reference)
    ref = confmerge.sweep(["conformal", "adaptive"], [0.1], seeds=8)
    assert all(same(rows[k], ref[k]) for k in rows)


def test_calibrations_save_and_load(tmp_path):
    cal = confmerge.calibrate("constant-velocity", episodes=30)
    cal.save(str(tmp_path / "calibration.bin"))
    again = confmerge.Calibration.load(str(tmp_path / "calibration.bin"))
    assert again.checksum == cal.checksum and again.num_candidates == 10
    rows = confmerge.sweep(["conformal"], [0.1], seeds=3, predictor="constant-velocity", calibration=tmp_path / "calibration.bin")
    assert len(rows["seed"]) == 3


class Broken:
    def __init__(self, output):
        self.output = output

    def stream(self):
        return self

    def reset(self, n):
        pass

    def step(self, obs):
        if isinstance(self.output, Exception):
            raise self.output
        return self.output(obs)


@pytest.mark.parametrize(
    "predictor, error, match",
    [
        (Broken(KeyError("inside")), KeyError, "inside"),
        (Broken(lambda obs: np.zeros((obs.shape[0], 3))), ValueError, r"shape \[\d+, 3\]"),
        (Broken(lambda obs: np.full((obs.shape[0], 10), np.nan)), ValueError, "must be finite"),
        (Broken(lambda obs: "soon"), ValueError, "array of times"),
        (object(), TypeError, "stream()"),
        ("kalman", ValueError, "unknown built-in predictor"),
    ],
)
def test_a_bad_predictor_is_an_error_not_a_silent_zero(predictor, error, match):
    with pytest.raises(error, match=match):
        confmerge.calibrate(predictor, episodes=5)
    if isinstance(predictor, Broken):
        cal = confmerge.calibrate("constant-velocity", episodes=5)
        with pytest.raises(error, match=match):
            confmerge.sweep(["conformal"], [0.1], seeds=2, predictor=predictor, calibration=cal)


def test_predictor_arguments_are_checked():
    with pytest.raises(ValueError, match="needs its calibration"):
        confmerge.sweep(["conformal"], [0.1], seeds=1, predictor="constant-velocity")
    with pytest.raises(ValueError, match="calibration= goes with predictor="):
        confmerge.make_policy("conformal", calibration=confmerge.Calibration.reference())
    with pytest.raises(TypeError, match="calibration must be"):
        confmerge.make_policy("conformal", predictor="constant-velocity", calibration=42)
    with pytest.raises(ValueError, match="episodes"):
        confmerge.calibrate("constant-velocity", episodes=0)
    with pytest.raises(ValueError, match="local executor"):
        confmerge.sweep(["conformal"], [0.1], seeds=1, predictor="constant-velocity", calibration=confmerge.Calibration.reference(), executor="ray")
    # A calibration of another scenario is refused, as a model of another scenario is.
    with pytest.raises(ValueError, match="made for scenario"):
        confmerge.make_policy("conformal", scenario="dense", predictor="constant-velocity", calibration=confmerge.Calibration.reference())


def test_a_predictor_on_the_lstm_stream_calibrates_past_one_streams_limit():
    # 100 calibration trajectories: batches of at most 64 HDVs, each on a fresh stream.
    wrapped = confmerge.calibrate(WrappedLstm(), episodes=100)
    rust = confmerge.calibrate("lstm", episodes=100)
    assert wrapped.trajectories == 100
    assert confmerge.open_loop_coverage(WrappedLstm(), wrapped, episodes=20)["cells"] > 0
    assert rust.trajectories == 100


def test_open_loop_coverage_refuses_a_calibration_of_other_candidates():
    with pytest.raises(ValueError, match="candidates"):
        confmerge.open_loop_coverage("constant-velocity", confmerge.Calibration.reference(), num_candidates=12, episodes=2)


def test_the_reference_stream_never_drops_hdvs():
    s = confmerge.ReferenceStream()
    s.reset(3)
    assert s.step(np.zeros((3, 8))).shape == (3, 10)
    assert s.step(np.zeros((4, 8))).shape == (4, 10)  # one came into view
    with pytest.raises(ValueError, match="fewer than"):
        s.step(np.zeros((2, 8)))
