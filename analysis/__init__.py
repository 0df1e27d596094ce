"""Offline analyzers over recordings: PCA planes, loss grids, the paper's four indices (Table 1).

Reads recordings through ``telemetry.open_recording``; never needs a live trainer.
"""

from analysis.core import (
    ActorTDTrajectory,
    AnalysisError,
    Landscape,
    MLPSpec,
    Plane,
    StateTD,
    actor_landscape,
    actor_loss,
    actor_td_trajectory,
    critic_landscape,
    critic_match_loss,
    evaluate_plane,
    grid_axes,
    landscape_indices,
    last_episode_traces,
    pca_plane,
    random_plane,
    state_td,
    streaming_pca_plane,
    td_by_episode,
)

__all__ = [
    "ActorTDTrajectory",
    "AnalysisError",
    "Landscape",
    "MLPSpec",
    "Plane",
    "StateTD",
    "actor_landscape",
    "actor_loss",
    "actor_td_trajectory",
    "critic_landscape",
    "critic_match_loss",
    "evaluate_plane",
    "grid_axes",
    "landscape_indices",
    "last_episode_traces",
    "pca_plane",
    "random_plane",
    "state_td",
    "streaming_pca_plane",
    "td_by_episode",
]
