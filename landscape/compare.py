"""``landscape compare``: the comparison of several runs written as OUT.rrd, OUT.npz and OUT.md.

OUT.npz keys (``<n>`` = ``critic`` or ``actor``; R runs, N checkpoints of all runs, run after run):

| key | shape | meaning |
| --- | --- | --- |
| ``runs``, ``labels``, ``run_ids`` | (R,) str | the recordings, their labels and run ids |
| ``<n>_loss`` | () str | the loss of the surfaces, in words |
| ``<n>_plane_kind`` | () str | ``"pca"`` or ``"hessian"`` |
| ``<n>_origin``, ``<n>_directions`` | (D,), (2, D) | the shared plane; orthonormal directions |
| ``<n>_explained_variance_ratio`` | (2,) | share of the union's variance along each direction |
| ``<n>_alphas``, ``<n>_betas`` | (A,), (B,) | the grid's axes (span: every run's trajectory) |
| ``<n>_values`` | (R, A, B) | run r's loss at (``alphas[i]``, ``betas[j]``); NaN where not finite |
| ``<n>_run_index`` | (N,) int | which run each checkpoint row belongs to |
| ``<n>_checkpoint_steps`` | (N,) | its recorded step |
| ``<n>_coords``, ``<n>_residuals`` | (N, 2), (N,) | (w − origin) · directions, and ‖d − P d‖ / ‖d‖ |
| ``<n>_checkpoint_values`` | (N,) | the true loss at each checkpoint, under its own run's loss |
| ``<n>_plane_values`` | (R, N) | run r's loss at each checkpoint's projection (its surface there) |
| ``<n>_final_loss`` | (R,) | each run's loss at its final checkpoint |
| ``<n>_interp_t`` | (T,) | t of every interpolation (0 and 1 included) |
| ``<n>_between_pairs`` | (P, 2) int | (a, b) run indices of each pair, a < b |
| ``<n>_between_values`` | (P, T) | L(t) of each pair (both runs' data) |
| ``<n>_between_barrier``, ``<n>_between_distance`` | (P,), (P,) | its barrier and ‖w_b − w_a‖ |
| ``<n>_within_values``, ``<n>_within_barrier`` | (R, T), (R,) | first → last checkpoint of each run |
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from analysis.compare import CompareOptions, Comparison, compare
from analysis.errors import AnalysisError
from landscape.outputs import write_npz, write_text
from landscape.reports.compare import comparison_report
from landscape.views.compare import compare_blueprint, log_network
from telemetry import open_recording
from telemetry.files import refuse_existing, replaced_whole
from telemetry.format import APPLICATION_ID


def comparison_arrays(c: Comparison) -> dict[str, np.ndarray]:
    """The comparison as the arrays of ``.npz``: the keys of the module docstring's table."""
    arrays = {
        "runs": np.asarray([str(p) for p in c.paths]),
        "labels": np.asarray(c.labels),
        "run_ids": np.asarray(c.run_ids),
    }
    for n, net in c.networks.items():
        p, surfaces = net.plane, net.surfaces
        arrays.update(
            {
                f"{n}_loss": np.asarray(surfaces[0].loss),
                f"{n}_plane_kind": np.asarray(p.kind),
                f"{n}_origin": p.origin,
                f"{n}_directions": p.directions,
                f"{n}_explained_variance_ratio": p.explained_variance_ratio,
                f"{n}_alphas": net.alphas,
                f"{n}_betas": net.betas,
                f"{n}_values": np.stack([surface.values for surface in surfaces]),
                f"{n}_run_index": net.run_index,
                f"{n}_checkpoint_steps": net.checkpoint_steps,
                f"{n}_coords": p.coords,
                f"{n}_residuals": p.residuals,
                f"{n}_checkpoint_values": np.concatenate([s.checkpoint_values for s in surfaces]),
                f"{n}_plane_values": np.stack([s.plane_values for s in surfaces]),
                f"{n}_final_loss": np.array([s.final_loss for s in surfaces]),
                f"{n}_interp_t": net.within[0].t,
                f"{n}_between_pairs": np.array([(a, b) for a, b, _ in net.between], dtype=np.int64),
                f"{n}_between_values": np.stack([line.values for _, _, line in net.between]),
                f"{n}_between_barrier": np.array([line.barrier for _, _, line in net.between]),
                f"{n}_between_distance": np.array([line.distance for _, _, line in net.between]),
                f"{n}_within_values": np.stack([line.values for line in net.within]),
                f"{n}_within_barrier": np.array([line.barrier for line in net.within]),
            }
        )
    return arrays


# --- files -----------------------------------------------------------------------------------------------


def output_paths(out: str | Path) -> tuple[Path, Path, Path]:
    """OUT.rrd, OUT.npz, OUT.md."""
    out = Path(out)
    return out, out.with_suffix(".npz"), out.with_suffix(".md")


def compare_files(
    runs: Sequence[str | Path], out: str | Path, options: CompareOptions | None = None, *, force: bool = False
) -> tuple[Comparison, Path]:
    """``landscape compare``: write OUT.rrd, OUT.npz and OUT.md for the recordings ``runs``; returns
    the comparison and the .rrd path. Refuses, before any work, to replace an existing output
    unless ``force``, and ever to write over one of the recordings."""
    options = options or CompareOptions()
    runs = [Path(r) for r in runs]
    outputs = output_paths(out)
    inputs = {r.resolve() for r in runs}
    for path in outputs:
        if path.resolve() in inputs:
            raise AnalysisError(f"{path}: is one of the recordings being compared; choose another -o")
        refuse_existing(path, force)
    with contextlib.ExitStack() as stack:
        recordings = [stack.enter_context(open_recording(r)) for r in runs]
        result = compare(recordings, options)
    rrd, npz, md = outputs
    recording_id = str(uuid.uuid5(uuid.NAMESPACE_URL, "rl-landscape/compare/" + "/".join(result.run_ids)))
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    markdown = comparison_report(result)
    with replaced_whole(rrd) as tmp:  # an interrupted comparison leaves no half file
        rec.save(str(tmp), default_blueprint=compare_blueprint(result))
        for net in result.networks.values():
            log_network(rec, result, net)
        rec.log("report", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)
        rec.flush()
        rec.disconnect()
    write_npz(npz, comparison_arrays(result))
    write_text(md, markdown)
    return result, rrd
