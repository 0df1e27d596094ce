"""Offline analyzers over recordings: PCA planes, loss grids, the paper's four indices (Table 1).

Reads recordings through ``telemetry.open_recording``; never needs a live trainer. Modules:
``recorded`` (what is read from a training recording), ``networks`` (MLPs rebuilt from recorded
layouts), ``planes`` (PCA and random planes), ``losses`` (batched losses over weight rows),
``grids`` (loss landscapes on a plane), ``indices`` (sharpness, curvature, basin),
``trajectories`` (TD and weight trajectories), ``fastgrid`` (the critic grid with the plane's
algebra), ``hessian`` (Hessian spectra, trace and plane), ``timeline`` (landscapes along training),
``interpolation`` and ``compare`` (1-D interpolation, several runs on one plane), ``run`` (one run
end to end: ``analyse``), ``programs`` (the batched evaluator of recorded network programs),
``executor`` (where grids and Hessians are computed), ``defaults``, ``rollouts`` (greedy flights
of recorded policies, batched), ``truth`` (the true cost beside the critic's view), ``evaluation``
(the final actor from random start states). Arrays and dataclasses out: the
application (:mod:`landscape`) writes them as reports and Rerun files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from telemetry.lazy import lazy_names

#: Each public name and the module that defines it: imported when first used, so that importing
#: the package (or one light module of it) does not load torch.
_PUBLIC = {
    "ActorTDTrajectory": "analysis.trajectories",
    "AnalysisError": "analysis.errors",
    "Checkpoints": "analysis.recorded",
    "GRID_MEMORY_BUDGET": "analysis.grids",
    "GridOptions": "analysis.grids",
    "HessianSpectrum": "analysis.hessian",
    "Landscape": "analysis.grids",
    "MLPSpec": "analysis.networks",
    "Plane": "analysis.planes",
    "RecordedTask": "analysis.recorded",
    "StateTD": "analysis.trajectories",
    "Evaluation": "analysis.evaluation",
    "Timeline": "analysis.timeline",
    "TruthSurface": "analysis.truth",
    "WeightLoss": "analysis.losses",
    "Workspace": "analysis.networks",
    "actor_landscape": "analysis.grids",
    "actor_loss": "analysis.losses",
    "actor_td_trajectory": "analysis.trajectories",
    "actor_training_loss": "analysis.losses",
    "check_resolution": "analysis.grids",
    "checkpoints": "analysis.recorded",
    "critic_landscape": "analysis.grids",
    "critic_match_loss": "analysis.losses",
    "critic_training_loss": "analysis.losses",
    "evaluate": "analysis.evaluation",
    "evaluate_plane": "analysis.grids",
    "evaluate_rows": "analysis.grids",
    "grid_axes": "analysis.grids",
    "grid_chunk": "analysis.grids",
    "hessian_plane": "analysis.hessian",
    "hessian_spectrum": "analysis.hessian",
    "landscape_indices": "analysis.indices",
    "last_episode_traces": "analysis.trajectories",
    "pca_plane": "analysis.planes",
    "random_plane": "analysis.planes",
    "sharpness": "analysis.indices",
    "state_td": "analysis.trajectories",
    "streaming_pca_plane": "analysis.planes",
    "td_by_episode": "analysis.trajectories",
    "timeline": "analysis.timeline",
    "torch_device": "analysis.networks",
    "training_loss": "analysis.recorded",
    "trajectory_plane": "analysis.planes",
    "truth_landscape": "analysis.truth",
}

__all__ = [
    "GRID_MEMORY_BUDGET",
    "ActorTDTrajectory",
    "AnalysisError",
    "Checkpoints",
    "Evaluation",
    "GridOptions",
    "HessianSpectrum",
    "Landscape",
    "MLPSpec",
    "Plane",
    "RecordedTask",
    "StateTD",
    "Timeline",
    "TruthSurface",
    "WeightLoss",
    "Workspace",
    "actor_landscape",
    "actor_loss",
    "actor_td_trajectory",
    "actor_training_loss",
    "check_resolution",
    "checkpoints",
    "critic_landscape",
    "critic_match_loss",
    "critic_training_loss",
    "evaluate",
    "evaluate_plane",
    "evaluate_rows",
    "grid_axes",
    "grid_chunk",
    "hessian_plane",
    "hessian_spectrum",
    "landscape_indices",
    "last_episode_traces",
    "pca_plane",
    "random_plane",
    "sharpness",
    "state_td",
    "streaming_pca_plane",
    "td_by_episode",
    "timeline",
    "torch_device",
    "training_loss",
    "trajectory_plane",
    "truth_landscape",
]


__getattr__, __dir__ = lazy_names(__name__, _PUBLIC)

if TYPE_CHECKING:
    from analysis.errors import AnalysisError
    from analysis.evaluation import Evaluation, evaluate
    from analysis.grids import (
        GRID_MEMORY_BUDGET,
        GridOptions,
        Landscape,
        actor_landscape,
        check_resolution,
        critic_landscape,
        evaluate_plane,
        evaluate_rows,
        grid_axes,
        grid_chunk,
    )
    from analysis.hessian import HessianSpectrum, hessian_plane, hessian_spectrum
    from analysis.indices import landscape_indices, sharpness
    from analysis.losses import (
        WeightLoss,
        actor_loss,
        actor_training_loss,
        critic_match_loss,
        critic_training_loss,
    )
    from analysis.networks import MLPSpec, Workspace, torch_device
    from analysis.planes import Plane, pca_plane, random_plane, streaming_pca_plane, trajectory_plane
    from analysis.recorded import Checkpoints, RecordedTask, checkpoints, training_loss
    from analysis.timeline import Timeline, timeline
    from analysis.trajectories import (
        ActorTDTrajectory,
        StateTD,
        actor_td_trajectory,
        last_episode_traces,
        state_td,
        td_by_episode,
    )
    from analysis.truth import TruthSurface, truth_landscape
