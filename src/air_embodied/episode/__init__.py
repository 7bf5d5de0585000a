"""One active-reconstruction episode: configuration, journal, evaluation, the loop."""

from .candidates import CandidateSet, candidate_poses
from .config import PROFILES, EpisodeConfig, Profile
from .journal import Journal, JournalError
from .loop import Episode, EpisodeError, run_episode
from .planners import PLANNERS, make_planner, planner_class, register_planner

__all__ = [
    "PLANNERS",
    "PROFILES",
    "CandidateSet",
    "Episode",
    "EpisodeConfig",
    "EpisodeError",
    "Journal",
    "JournalError",
    "Profile",
    "candidate_poses",
    "make_planner",
    "planner_class",
    "register_planner",
    "run_episode",
]
