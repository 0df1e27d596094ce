"""Greedy evaluation from random start states (analysis.evaluation, ``landscape evaluate``) on
synthetic spacecraft recordings whose outcomes are known: a controller that applies no torque leaves
the spacecraft where it starts, and quaternion feedback (a PD law) regulates it from every start."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mcap.reader import make_reader

import dynamics
from agents.networks import layout
from analysis.evaluation import evaluate
from analysis.recorded import SPACECRAFT_PRODUCER
from dynamics import AttitudeTask
from telemetry import Recorder, open_recording
from telemetry.wire import FieldSpec

TASK = AttitudeTask(max_steps=2000)


def spacecraft_recording(path, actor_weights: np.ndarray):
    """A recording as the trainer writes one (its producer, task config, a linear actor's layout),
    whose last actor checkpoint is ``actor_weights`` (W (3, 7) row-major, then b (3,))."""
    config = {
        "task": {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(TASK).items()
        },
        "agent": {"gamma": 0.95},
        "saturation_threshold": 0.99,
    }
    actor_layout = layout("actor", 0, TASK.max_torque)
    with Recorder(path, config=config, seed=0, extra_metadata={"producer": SPACECRAFT_PRODUCER}) as rec:
        rec.add_step_stream("train", [FieldSpec("state", (7,))])
        rec.add_vector_stream("actor", actor_layout["dim"], actor_layout)
        rec.start()
        for step in range(3):
            rec.record_step("train", step, 0, step * TASK.dt, state=np.zeros(7))
            rec.record_vector("actor", step, 0, step * TASK.dt, actor_weights * (step / 2))
    return path


def pd_weights(kp: float = 4.0, kd: float = 3.0) -> np.ndarray:
    """u = u_max tanh(−kp q_v − kd ω): quaternion feedback, globally stabilising (Wie et al. 1989)."""
    gain = np.zeros((3, 7))
    gain[:, 1:4], gain[:, 4:] = -kp * np.eye(3), -kd * np.eye(3)
    return np.concatenate([gain.ravel(), np.zeros(3)])


def test_no_torque_leaves_the_spacecraft_where_it_starts(tmp_path):
    path = spacecraft_recording(tmp_path / "zero.mcap", np.zeros(24))
    angles = np.array([0.5, 0.9, 2.0, 30.0])
    axes = np.array([[1.0, 0, 0], [0, 1, 0], [0.3, -0.2, 0.9], [1, 1, 1]])
    attitudes = np.array([dynamics.axis_angle_quaternion(a, np.deg2rad(t)) for a, t in zip(axes, angles)])
    with open_recording(path) as rec:
        e = evaluate(rec, attitudes=attitudes, rates=np.zeros((4, 3)))
    np.testing.assert_allclose(e.start_angle_deg, angles, rtol=1e-12)
    np.testing.assert_allclose(e.final_attitude_error_deg, angles, rtol=1e-9)  # at rest, no torque: stays
    np.testing.assert_array_equal(e.success, [True, True, False, False])  # the 1° criterion
    assert (e.steps == TASK.max_steps).all() and not e.terminated.any()
    assert (e.saturation_fraction == 0).all()


def test_quaternion_feedback_regulates_from_every_random_start(tmp_path):
    path = spacecraft_recording(tmp_path / "pd.mcap", pd_weights())
    with open_recording(path) as rec:
        e = evaluate(rec, starts=16, max_angle_deg=60.0, max_rate=0.05, seed=3)
    assert e.start_angle_deg.max() > 30.0 and (np.linalg.norm(e.start_rate, axis=1) > 0).all()
    assert e.success.all() and e.success_rate == 1.0
    assert (e.final_attitude_error_deg < 0.01).all() and (e.final_angular_rate < 1e-3).all()
    assert e.actor_step == 2  # the last checkpoint is the one flown


def test_a_runaway_controller_terminates_and_fails(tmp_path):
    weights = np.zeros(24)
    weights[21:] = [3.0, -2.0, 2.0]  # a constant torque near the limit: the spacecraft tumbles away
    path = spacecraft_recording(tmp_path / "push.mcap", weights)
    with open_recording(path) as rec:
        e = evaluate(rec, starts=4, max_rate=0.0, seed=0)
    assert e.terminated.all() and not e.success.any()
    # 0.5 tanh(3) is at the saturation threshold (0.99 of the limit), 0.5 tanh(2) is not: a third
    assert (e.steps < TASK.max_steps).all()
    np.testing.assert_array_equal(e.saturation_fraction, 1 / 3)


def test_the_evaluation_stream_holds_each_start_s_outcome(tmp_path, cli):
    path = spacecraft_recording(tmp_path / "pd.mcap", pd_weights())
    done = cli("evaluate", path, "--starts", 8, "--max-angle", 45, "--seed", 5)
    assert done.returncode == 0, done.stderr
    assert "8 of 8 random starts succeeded" in done.stdout
    out = tmp_path / "pd.evaluate.mcap"
    with open_recording(path) as rec:
        expected = evaluate(rec, starts=8, max_angle_deg=45.0, seed=5)
    with open_recording(out) as rec:
        stream = rec.scalars("starts")
        assert rec.config["evaluated"] == str(path) and rec.config["starts"] == 8
    np.testing.assert_array_equal(stream["success"], expected.success)
    np.testing.assert_array_equal(stream["final_attitude_error_deg"], expected.final_attitude_error_deg)
    np.testing.assert_array_equal(stream["start_attitude"], expected.start_attitude)
    with open(out, "rb") as f:  # a third-party reader sees one message per start
        reader = make_reader(f)
        messages = [m for _, channel, m in reader.iter_messages() if channel.topic == "/starts"]
    assert len(messages) == 8
    verify = __import__("subprocess").run(["rerun", "rrd", "verify", str(out.with_suffix(".rrd"))],
                                          capture_output=True, text=True)  # fmt: skip
    assert verify.returncode == 0, verify.stderr
    assert "8 of 8" in out.with_suffix(".md").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--max-angle", "200"], "start angle must be in [0, 180]"),
        ([], "already exists"),
    ],
)
def test_bad_evaluations_are_refused_in_one_line(args, message, tmp_path, cli):
    path = spacecraft_recording(tmp_path / "pd.mcap", pd_weights())
    out = tmp_path / "pd.evaluate.mcap"
    out.write_bytes(b"kept")
    if message != "already exists":
        args = [*args, "--force"]
    done = cli("evaluate", path, "--starts", 2, *args)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert message in lines[0]
    assert out.read_bytes() == b"kept"


def test_a_run_that_is_not_a_spacecraft_s_is_refused(tmp_path, cli):
    with Recorder(tmp_path / "other.mcap", config={}, seed=0) as rec:
        rec.add_step_stream("train", [FieldSpec("state", (3,))])
        rec.start()
    done = cli("evaluate", tmp_path / "other.mcap")
    assert done.returncode == 2 and "needs a spacecraft run" in done.stderr
    assert not (tmp_path / "other.evaluate.mcap").exists()
