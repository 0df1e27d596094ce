"""Offline analyzers over recordings: PCA planes, loss grids, the paper's four indices (Table 1).

Reads recordings through ``telemetry.open_recording``; never needs a live trainer. Modules:
``recorded`` (what is read from a training recording), ``networks`` (MLPs rebuilt from recorded
layouts), ``planes`` (PCA and random planes), ``losses`` (batched losses over weight rows),
``grids`` (loss landscapes on a plane), ``indices`` (sharpness, curvature, basin),
``trajectories`` (TD and weight trajectories), ``fastgrid`` (the critic grid with the plane's
algebra), ``hessian`` (Hessian spectra, trace and plane), ``timeline`` (landscapes along training),
``interpolation`` and ``compare`` (1-D interpolation, several runs on one plane), ``run`` (one run
end to end: ``analyse``, ``analyse_file``, the report; not imported here, as it loads Rerun),
``rerun_log`` (Rerun views).
"""

from analysis.errors import AnalysisError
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

__all__ = [
    "GRID_MEMORY_BUDGET",
    "ActorTDTrajectory",
    "AnalysisError",
    "Checkpoints",
    "GridOptions",
    "HessianSpectrum",
    "Landscape",
    "MLPSpec",
    "Plane",
    "RecordedTask",
    "StateTD",
    "Timeline",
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
]
