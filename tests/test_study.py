"""`landscape study`: a tiny study end to end, and its refusals."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

import landscape.cli
from landscape import study as run

RERUN = [sys.executable, "-m", "rerun"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("s") / "study"
    code = landscape.cli.main(
        [
            "study",
            "--episodes",
            "2",
            "--steps",
            "150",
            "--seeds",
            "0-1",
            "--out",
            str(out),
            "--resolution",
            "7",
            "--workers",
            "2",
            "--no-progress",
            "--rrd",
        ]
    )
    assert code == 0
    return out


def test_the_parallel_groups_record_each_run_as_its_group_trained_alone_here(study, tmp_path):
    """The study trained 2 groups in 2 processes: each run's recording equals training its group in
    this process, so no run was mixed up with another between processes."""
    from agents.config import DEFAULT_VARIANTS, VARIANTS
    from agents.train import output_paths, train_agents
    from landscape.planner import checkpoint_stride
    from telemetry import open_recording

    variants, seeds = list(DEFAULT_VARIANTS), [0, 1]
    agents = output_paths(tmp_path, [VARIANTS[v] for v in variants], seeds)
    for group in run.study_groups(variants, seeds, 2):
        mine = [agents[i] for i in group]
        train_agents(mine, episodes=2, steps=150, weights_every=checkpoint_stride(2, 150), progress=False)
        for agent in mine:
            with open_recording(agent.path) as here, open_recording(study / agent.path.name) as there:
                for stream in ("train", "episodes", "evaluation"):
                    a, b = here.scalars(stream), there.scalars(stream)
                    assert len(a["step"]) > 0
                    for field in set(a) - {"wall_time"}:
                        np.testing.assert_array_equal(
                            a[field], b[field], err_msg=f"{agent.path} {stream} {field}"
                        )


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_each_analysis_is_its_own_recordings(tmp_path, workers):
    """run_study here (1 worker) and in 2 processes: each run's analysis equals analysing its
    recording here on one thread, so no analysis was attached to another run."""
    from analysis.executor import hold_threads
    from analysis.run import AnalysisOptions, analyse
    from telemetry import open_recording

    options = AnalysisOptions(resolution=7, samples=64, probes=16)
    result = run.run_study(
        ["basic", "remedy"],
        [0, 3],
        episodes=2,
        steps=100,
        out=tmp_path / "s",
        analysis=options,
        progress=False,
        workers=workers,
    )
    import torch

    threads = torch.get_num_threads()
    hold_threads(1)
    try:
        for variant, runs in result.runs.items():
            assert [r.seed for r in runs] == [0, 3]
            for r in runs:
                assert r.analysis.recording_path == tmp_path / "s" / f"{variant}-seed{r.seed}.mcap"
                with open_recording(r.analysis.recording_path) as rec:
                    here = analyse(rec, options)
                np.testing.assert_array_equal(here.critic.values, r.analysis.critic.values)
                np.testing.assert_array_equal(here.actor.values, r.analysis.actor.values)
                assert here.evaluation == r.analysis.evaluation
    finally:
        hold_threads(threads)


def test_tiny_study_writes_a_verified_recording_with_every_surface(study):
    rrd = study / "study.rrd"
    verify = subprocess.run([*RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    import rerun as rr

    store = rr.chunk.RrdReader(str(rrd)).store()
    entities = {str(c.entity_path) for c in store.stream()}
    for variant in ("basic", "target", "stabilized-tps", "stabilized"):
        for seed in (0, 1):
            for land in ("critic_landscape", "actor_landscape"):
                assert f"/{variant}/seed{seed}/{land}/surface" in entities
            assert (study / f"{variant}-seed{seed}.mcap").exists()
    assert "/comparison/td_plot" in entities and "/report" in entities
    printed = subprocess.run([*RERUN, "rrd", "print", "-v", str(rrd)], capture_output=True, text=True).stdout
    assert "blueprint" in printed.lower()  # the default blueprint travels with the file
    assert not list(study.parent.glob("study.partial-*"))


VARIANTS = ["basic", "target", "stabilized-tps", "stabilized", "remedy", "remedy-random"]  # in order


def _static(rrd, entity: str, column: str) -> list:
    """The values of a static component column of ``entity`` in a .rrd."""
    import rerun as rr

    chunks = rr.chunk.RrdReader(str(rrd)).store().stream().filter(content=entity, is_static=True)
    return [v for c in chunks for row in c.to_record_batch().column(column).to_pylist() for v in row]


def _view_names(rrd) -> set[str]:
    """The view names of the blueprint embedded in a .rrd."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(rrd))
    column = "ViewBlueprint:display_name"
    batches = [c.to_record_batch() for c in reader.store(store=reader.blueprints()[0]).stream()]
    return {
        n for b in batches if column in b.schema.names for row in b.column(column).to_pylist() for n in row
    }


def test_comparison_names_its_bars_by_variant_and_every_2d_plot_names_its_axes(study):
    rrd = study / "study.rrd"
    bar_plots = ("final_attitude_error_deg", "torque_saturation", "evaluation_error_deg", "critic_sharpness",
                 "critic_anisotropy", "critic_basin")  # fmt: skip
    td = "/comparison/td_plot"
    assert _static(rrd, f"{td}/axes/names", "Points2D:labels") == ["episode", "mean |TD| (log scale)"]
    legend = _static(rrd, f"{td}/axes/legend", "Points2D:labels")
    numbered = [f"{i + 1} {v}" for i, v in enumerate(VARIANTS)]
    assert legend in (VARIANTS, numbered)  # the key of numbered bars where names do not fit under them
    for bars in bar_plots:
        # The x tick labels: one per bar, the variant's name under it (wrapped after a "-" to fit), or
        # its number in the key above where even that does not fit.
        ticks = _static(rrd, f"/comparison/{bars}/axes/x_ticks", "Points2D:labels")
        ticks = [t.replace("\n", "") for t in ticks]
        keyed = legend == numbered and ticks == [str(i + 1) for i in range(len(VARIANTS))]
        assert ticks == VARIANTS or keyed
        values = _static(rrd, f"/comparison/{bars}/values", "Points2D:labels")
        assert len(values) == len(VARIANTS) and all(v[0].isdigit() for v in values)
        assert len(_static(rrd, f"/comparison/{bars}/seeds", "Points2D:positions")) == len(VARIANTS) * 2
    assert _static(rrd, f"{td}/axes/x_ticks", "Points2D:labels") == ["0", "1"]  # 2 episodes
    decades = _static(rrd, f"{td}/axes/y_ticks", "Points2D:labels")
    assert len(decades) >= 2 and all(re.fullmatch(r"1e-?\d+|0\.0*1|10*", t) for t in decades)  # log axis
    for variant in VARIANTS:
        root = f"/{variant}/seed0"
        assert _static(rrd, f"{root}/td_by_episode/plot/axes/names", "Points2D:labels") == [
            "episode",
            "TD error",
        ]
        x_name, y_name = _static(rrd, f"{root}/state_td/axes/names", "Points2D:labels")
        assert x_name.startswith("state PC1") and y_name == "TD error"
    names = _view_names(rrd)
    assert {
        "Final attitude error, last training episode, dots: seeds",
        "Final attitude error, greedy evaluation, dots: seeds",
        "Critic sharpness, dots: seeds",
    } <= names
    # the greedy evaluation's bars: the mean over seeds of each run's recorded evaluation episode
    from telemetry import open_recording

    labels = _static(rrd, "/comparison/evaluation_error_deg/values", "Points2D:labels")
    for variant, label in zip(VARIANTS, labels):
        errors = []
        for seed in (0, 1):
            with open_recording(study / f"{variant}-seed{seed}.mcap") as rec:
                errors.append(np.rad2deg(rec.scalars("evaluation")["attitude_error"][-1]))
        assert label == f"{np.mean(errors):.1f}°"
    assert "Mean |TD| by episode, all variants, log scale (faint: ± std over seeds)" in names
    assert "Legend" not in names  # the bars name themselves


def test_a_trained_run_opens_on_grouped_plots_with_the_torque_limit(study):
    import pyarrow as pa
    import rerun as rr

    rrd = study / "target-seed0.rrd"
    verify = subprocess.run([*RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    assert {
        "Quaternion q",
        "Angular velocity ω [rad/s]",
        "Control torque [N·m], limit ±0.5",
        "TD error, TD target and critic value",
        "Episode TD error",
        "Weight norms ‖w‖",
        "train/noise",  # a field no group plots, in the second tab
    } <= _view_names(rrd)
    store = rr.chunk.RrdReader(str(rrd)).store()

    def table(entity):
        return pa.Table.from_batches(
            [c.to_record_batch() for c in store.stream().filter(content=entity, is_static=False)]
        )

    limit, td = table("/lines/train/action"), table("/train/td_error")
    assert all(v == [0.5, -0.5] for v in limit.column("Scalars:scalars").to_pylist())
    steps = td.column("step").to_pylist()
    evaluation = table("/evaluation/attitude_error").column("step").to_pylist()  # recorded after training
    assert min(evaluation) == max(steps) + 1
    # the limit is drawn over the whole run, the greedy evaluation episode included
    assert (min(limit.column("step").to_pylist()), max(limit.column("step").to_pylist())) == (
        min(steps),
        max(evaluation),
    )
    quaternion = table("/train/state/quaternion").column("Scalars:scalars").to_pylist()
    assert len(quaternion) == len(steps) and all(len(q) == 4 for q in quaternion)
    assert _static(rrd, "/train/state/angular_velocity", "SeriesLines:names") == ["ω1", "ω2", "ω3"]


def test_report_has_a_row_per_variant_with_finite_numbers(study):
    report = (study / "report.md").read_text()
    main = report.split("## Greedy evaluation")[0]
    evaluation = report.split("## Greedy evaluation")[1].split("## Does the critic tell")[0]
    truth = report.split("## Does the critic tell")[1].split("## The landscapes side by side")[0]
    side_by_side = report.split("## The landscapes side by side")[1].split("## Against the paper")[0]
    for variant in VARIANTS:
        # critic vs truth (ρ, cosine: in [-1, 1]) and the random starts (runs of the 2 seeds >= 90 %)
        (row,) = [line for line in truth.splitlines() if line.startswith(f"| {variant} |")]
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 6 and re.fullmatch(r"\d/2", cells[5]), row
        for cell in cells[1:3]:
            assert all(-1 <= float(x) <= 1 for x in re.findall(r"-?\d+\.\d+", cell.split("±")[0])), row
        for section, width in ((evaluation, 7), (side_by_side, 9)):
            (row,) = [line for line in section.splitlines() if line.startswith(f"| {variant} |")]
            assert len(row.strip("|").split("|")) == width, (variant, row)
            assert re.search(r"\| \d/2 \|", row)  # greedy successes of the 2 seeds, from the streams
        rows = [line for line in main.splitlines() if line.startswith(f"| {variant} |")]
        assert len(rows) == 1, variant
        cells = [c.strip() for c in rows[0].strip("|").split("|")]
        assert len(cells) == 10
        numbers = [float(x) for c in cells[2:6] for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", c)]
        assert numbers and all(n == n and abs(n) != float("inf") for n in numbers)
    assert "Against the paper" in report and "TPS and critic sharpness" in report
    assert "2 seeds" in report


def test_study_refuses_unknown_variants_and_a_previous_study(study, tmp_path, cli):
    out = cli("study", "--variants", "nope", "--out", str(tmp_path / "x"))
    assert out.returncode == 2 and "unknown variant" in out.stderr and "Traceback" not in out.stderr
    before = {p.name: p.stat().st_mtime_ns for p in study.iterdir()}
    again = cli("study", "--episodes", "1", "--steps", "20", "--out", str(study))
    assert again.returncode == 2 and "previous study" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    assert {p.name: p.stat().st_mtime_ns for p in study.iterdir()} == before  # untouched


def test_a_bad_resolution_is_a_usage_error_and_writes_nothing(tmp_path, cli):
    out = cli("study", "--resolution", "4", "--out", str(tmp_path / "s"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--resolution" in out.stderr.strip().splitlines()[-1] and "odd" in out.stderr
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob("s.partial-*"))


def test_a_viewer_that_does_not_come_up_is_a_viewer_error_not_an_existing_recording(tmp_path, monkeypatch):
    import rerun as rr

    from landscape import study as run
    from landscape.study import ViewerError
    from telemetry import RecordingExistsError

    monkeypatch.setattr(rr, "spawn", lambda **kwargs: None)  # no viewer starts (no display)
    monkeypatch.setattr(run, "SPAWN_TIMEOUT_S", 0.5)
    monkeypatch.setattr(run, "SPAWN_PORT", 1)  # nothing listens there
    with pytest.raises(ViewerError, match="--spawn") as err:
        run.run_study(["basic"], [0], episodes=1, steps=10, out=tmp_path / "s", spawn=True)
    assert not isinstance(err.value, RecordingExistsError)
    assert not (tmp_path / "s").exists() and not list(tmp_path.glob("s.partial-*"))
    code = landscape.cli.main(
        ["study", "--spawn", "--episodes", "1", "--steps", "10", "--out", str(tmp_path / "s")]
    )
    assert code == 2


@pytest.mark.slow
def test_sigterm_ends_a_parallel_study_leaving_the_previous_one_and_no_worker(tmp_path):
    """SIGTERM (as Ctrl-C) while 2 worker processes train: exit 130, the previous study in OUT is
    untouched, no partial folder is left, and every worker process has exited."""
    import signal
    import time

    import psutil

    out = tmp_path / "study"
    out.mkdir()
    (out / "report.md").write_text("the previous study\n")
    cmd = [sys.executable, "-m", "landscape.cli", "study", "--episodes", "1000", "--workers", "2"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(out), "--force", "--no-progress"], stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 120
        while len(list(tmp_path.glob("study.partial-*/*.mcap"))) < 5:  # both groups recording
            assert proc.poll() is None and time.monotonic() < deadline, "the study ended or never started"
            time.sleep(0.2)
        workers = psutil.Process(proc.pid).children(recursive=True)
        assert len(workers) >= 2
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert (out / "report.md").read_text() == "the previous study\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study"]
    _, alive = psutil.wait_procs(workers, timeout=30)
    assert not alive


#: A progress bar's text (``training:  40%|...``), wherever it is in a line.
BAR = re.compile(r"\w+: +\d+%\|")


@pytest.mark.slow
def test_a_parallel_study_shows_one_bar_at_a_time_and_every_other_line_whole(tmp_path, cli):
    """Two workers train and analyse at once, stderr no terminal (as in a log file): one bar is live at
    a time (tqdm's second position moves the cursor, ESC[A, which a log file shows as garbage), and
    every line printed is a line of its own, never glued to a bar's."""
    args = ["--variants", "basic,remedy", "--episodes", "1", "--steps", "50", "--resolution", "5"]
    out = cli("study", *args, "--workers", "2", "--out", tmp_path / "s")
    assert out.returncode == 0, out.stderr
    assert "\x1b[" not in out.stderr
    lines = [line for line in re.split(r"[\r\n]", out.stderr) if line.strip()]
    bars = [line for line in lines if BAR.search(line)]
    assert {line.split(":")[0] for line in bars} == {"training", "analysing"}
    for line in bars:
        assert len(BAR.findall(line)) == 1 and BAR.match(line), line  # one bar, alone on its line
    # the training bar closes (at 100 %) before the analysis bar opens: never one between the other's
    first, last = lines.index(next(b for b in bars if b.startswith("analysing"))), lines.index(bars[-1])
    assert not any(line.startswith("training") for line in lines[first:last])


def test_a_study_workers_lines_reach_the_driver_whole(capsys):
    import io
    import queue

    from tqdm import tqdm

    from landscape.study_workers import ToDriver

    messages = queue.Queue()
    stderr = ToDriver(messages)
    print("run basic-seed0: diverged", file=stderr)
    stderr.write("half a ")
    stderr.write("line\nand the ")
    assert [messages.get_nowait() for _ in range(messages.qsize())] == [
        "run basic-seed0: diverged",
        "half a line",
    ]
    messages.put(3)
    messages.put("a warning")
    with tqdm(total=10, file=io.StringIO()) as bar:
        run._drain(messages, bar, training=True)
        assert bar.n == 3 and messages.empty()
    assert capsys.readouterr().err == "a warning\n"
