"""The recording contract (docs/recording-format.md), checked as a third party would check it.

Nothing of rl-landscape is imported here: a fresh run is trained and analysed through the
``landscape`` command line, then read with only ``mcap``, ``protobuf`` and numpy by following the
document - the layout JSON rebuilds both networks in float64, the ``/train`` fields give the samples -
and grid points of ``landscape analyze``'s ``.npz`` are recomputed from scratch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

#: float32 evaluation in the analyzer against float64 here, means over a few hundred samples.
RTOL = 2e-5


def _landscape(cli, *args: str) -> None:
    out = cli(*args)
    assert out.returncode == 0, out.stderr


@pytest.fixture(scope="module", params=["basic", "stabilized-tps"])
def analysed(request, tmp_path_factory, cli) -> tuple[Path, dict]:
    """A fresh run of the variant and ``landscape analyze --trained-loss`` of it: (MCAP, npz arrays).
    basic: both networks move (PCA planes), ½e²; stabilized-tps: Huber, cost scaling, TPS, actor L2,
    and an actor still frozen after 900 steps (a random plane)."""
    out = tmp_path_factory.mktemp("contract")
    _landscape(
        cli,
        "train", "--variant", request.param, "--episodes", "3", "--steps", "300",
        "--weights-every", "50", "--out", str(out), "--no-rrd", "--no-progress",
    )  # fmt: skip
    run = out / f"{request.param}-seed0.mcap"
    _landscape(
        cli, "analyze", str(run), "--resolution", "7", "--samples", "300", "--probes", "64", "--trained-loss"
    )
    with np.load(run.with_suffix(".analysis.npz")) as npz:
        return run, dict(npz)


class ThirdPartyRecording:
    """What the document says to do, with mcap + protobuf + numpy only."""

    def __init__(self, path: Path) -> None:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            self.metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            self.steps: dict[str, dict[str, np.ndarray]] = {}
            self.vectors: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            rows: dict[str, list] = {}
            classes = {}
            for schema, channel, message in reader.iter_messages():
                if schema.id not in classes:
                    pool = descriptor_pool.DescriptorPool()
                    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                        pool.Add(fd)
                    classes[schema.id] = message_factory.GetMessageClass(
                        pool.FindMessageTypeByName(schema.name)
                    )
                rows.setdefault(channel.topic, []).append(classes[schema.id].FromString(message.data))
        self.run = self.metadata["rl_landscape.run"]
        self.config = json.loads(self.run["config"])
        for stream, fields in json.loads(self.run["step_streams"]).items():
            records = rows.get(f"/{stream}", [])
            columns = {"step": np.array([r.step for r in records])}
            for spec in fields:
                columns[spec["name"]] = np.array([np.array(getattr(r, spec["name"])) for r in records])
            self.steps[stream] = columns
        for name in json.loads(self.run["vector_streams"]):
            records = rows[f"/vectors/{name}"]
            self.vectors[name] = (
                np.array([r.step for r in records]),
                np.array([np.array(r.values, dtype=np.float32) for r in records]),
            )

    def layout(self, name: str) -> dict:
        return json.loads(self.metadata[f"rl_landscape.layout.{name}"]["layout"])


def mlp(layout: dict, flat: np.ndarray):
    """The network a layout describes, in float64: inputs scaled, tanh on the hidden layers, the
    output activation on the last, then the output scale; weights (out, in) row-major."""
    spec = layout["mlp"]
    sizes, flat = spec["sizes"], np.asarray(flat, np.float64)
    tensors = {t["name"]: t for t in layout["tensors"]}
    names = [t["name"] for t in layout["tensors"]]
    layers = []
    for k in range(len(sizes) - 1):
        w, b = tensors[names[2 * k]], tensors[names[2 * k + 1]]
        weight = flat[w["offset"] : w["offset"] + w["size"]].reshape(w["shape"])
        bias = flat[b["offset"] : b["offset"] + b["size"]]
        assert weight.shape == (sizes[k + 1], sizes[k]) and bias.shape == (sizes[k + 1],)
        layers.append((weight, bias))
    scale = np.asarray(spec.get("input_scale", np.ones(sizes[0])), np.float64)

    def forward(inputs: np.ndarray) -> np.ndarray:
        h = np.asarray(inputs, np.float64) * scale
        for k, (weight, bias) in enumerate(layers):
            h = h @ weight.T + bias
            if k < len(layers) - 1:
                assert spec["activation"] == "tanh"
                h = np.tanh(h)
        if spec["output_activation"] == "tanh":
            h = np.tanh(h)
        return h * spec["output_scale"]

    return forward


GRID_POINTS = [(3, 3), (0, 0), (0, 6), (6, 0), (6, 6), (1, 4), (5, 2)]  # centre, corners, interior


def spread(n_total: int, n: int) -> np.ndarray:
    """The documented choice of samples: ``n`` indices evenly over the run, first and last included."""
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(np.int64))


def plane_point(npz: dict, prefix: str, i: int, j: int) -> np.ndarray:
    """origin + α_i δ + β_j η, in float64."""
    origin, (delta, eta) = npz[f"{prefix}_origin"], npz[f"{prefix}_directions"]
    return origin + npz[f"{prefix}_alphas"][i] * delta + npz[f"{prefix}_betas"][j] * eta


def check_plane(npz: dict, prefix: str, checkpoints: np.ndarray) -> None:
    """The plane is the documented one: origin at the final checkpoint; for a PCA plane the top two
    principal directions of w_i − w_final (centred), for a random one unit-free directions."""
    w = checkpoints.astype(np.float64)
    np.testing.assert_array_equal(npz[f"{prefix}_origin"], w[-1])
    directions = npz[f"{prefix}_directions"]
    if str(npz[f"{prefix}_plane_kind"]) == "pca":
        d = w - w[-1]
        _, s, vt = np.linalg.svd(d - d.mean(axis=0), full_matrices=False)
        for k in range(2):  # the same directions up to sign
            assert abs(float(vt[k] @ directions[k])) == pytest.approx(1.0, abs=1e-6)
        np.testing.assert_allclose(
            npz[f"{prefix}_explained_variance_ratio"], (s**2 / (s**2).sum())[:2], rtol=1e-6
        )
        np.testing.assert_allclose(npz[f"{prefix}_coords"], d @ directions.T, rtol=1e-6, atol=1e-9)
    else:
        assert not np.any(w - w[-1]), "a random plane only where the network never moved"
    # axes: odd, centred on 0, out to the projected trajectory's extent (1 where it is 0) × 1.25
    extent = np.abs(npz[f"{prefix}_coords"]).max(axis=0)
    extent = np.where(extent > 0, extent, 1.0)
    for axis, k in ((npz[f"{prefix}_alphas"], 0), (npz[f"{prefix}_betas"], 1)):
        expected = np.linspace(-1.25 * extent[k], 1.25 * extent[k], 7)
        np.testing.assert_allclose(axis, expected, rtol=1e-12, atol=1e-12 * extent[k])
        assert axis[3] == 0.0


def test_a_third_party_rebuilds_both_networks_and_recomputes_the_critic_grid(analysed):
    path, npz = analysed
    rec = ThirdPartyRecording(path)
    train = rec.steps["train"]
    np.testing.assert_array_equal(train["step"], np.arange(len(train["step"])))  # unique, in order
    steps, critics = rec.vectors["critic"]
    assert np.all(np.diff(steps) > 0)
    check_plane(npz, "critic", critics)
    layout = rec.layout("critic")
    assert layout["dim"] == critics.shape[1] == sum(t["size"] for t in layout["tensors"])
    # the reference samples: recorded (x_t, u_t) and TD targets y_t, spread evenly over the run
    idx = spread(len(train["step"]), 300)
    np.testing.assert_array_equal(npz["critic_sample_steps"], train["step"][idx])
    inputs = np.concatenate([train["state"][idx], train["action"][idx]], axis=1)
    targets = train["td_target"][idx]
    loss = rec.layout("critic")["training_loss"]
    for i, j in GRID_POINTS:
        values = mlp(layout, plane_point(npz, "critic", i, j))(inputs)[:, 0]
        error = values - targets
        assert npz["critic_values"][i, j] == pytest.approx(np.mean(error**2), rel=RTOL), (i, j)
        if loss["kind"] == "huber":
            kappa = loss["kappa"]
            trained = np.where(np.abs(error) <= kappa, 0.5 * error**2, kappa * (np.abs(error) - 0.5 * kappa))
        else:
            assert loss["kind"] == "half_squared"
            trained = 0.5 * error**2
        assert npz["critic_trained_values"][i, j] == pytest.approx(np.mean(trained), rel=RTOL), (i, j)
    # the critic value recorded at each step is the critic before that step's update: at a recorded
    # checkpoint (weights after the update of step s) it predicts J(x_{s+1}, u_{s+1})
    s = int(steps[len(steps) // 2])
    z = np.concatenate([train["state"][s + 1], train["action"][s + 1]])[None]
    k = int(np.searchsorted(steps, s))
    assert mlp(layout, critics[k])(z)[0, 0] == pytest.approx(train["critic_value"][s + 1], rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(train["td_error"], train["td_target"] - train["critic_value"], atol=1e-6)


def test_a_third_party_recomputes_the_actor_grid_under_the_frozen_final_critic(analysed):
    path, npz = analysed
    rec = ThirdPartyRecording(path)
    train = rec.steps["train"]
    _, actors = rec.vectors["actor"]
    _, critics = rec.vectors["critic"]
    check_plane(npz, "actor", actors)
    actor_layout, critic = rec.layout("actor"), mlp(rec.layout("critic"), critics[-1])
    idx = spread(len(train["step"]), 64)
    np.testing.assert_array_equal(npz["actor_sample_steps"], train["step"][idx])
    states = train["state"][idx]
    l2 = rec.layout("actor")["training_loss"]["l2"]
    for i, j in GRID_POINTS:
        w = plane_point(npz, "actor", i, j)
        actions = mlp(actor_layout, w)(states)
        value = np.mean(critic(np.concatenate([states, actions], axis=1))[:, 0])
        assert npz["actor_values"][i, j] == pytest.approx(value, rel=RTOL, abs=1e-6), (i, j)
        trained = value + 0.5 * l2 * float(w @ w)
        assert npz["actor_trained_values"][i, j] == pytest.approx(trained, rel=RTOL, abs=1e-6), (i, j)
    # the recorded action is the actor's output plus the exploration noise, clipped to the limit:
    # the actor that acted at step s+1 is the one recorded after the update of step s
    steps, _ = rec.vectors["actor"]
    max_torque = rec.config["task"]["max_torque"]
    for k in range(len(steps) - 1):
        s = int(steps[k])
        mean = mlp(actor_layout, actors[k])(train["state"][s + 1][None])[0]
        expected = np.clip(mean + train["noise"][s + 1], -max_torque, max_torque)
        np.testing.assert_allclose(train["action"][s + 1], expected, atol=1e-6)
