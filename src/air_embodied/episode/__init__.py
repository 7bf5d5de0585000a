"""One active-reconstruction episode: configuration, journal, evaluation, the loop."""

from .config import PROFILES, EpisodeConfig, Profile
from .journal import Journal, JournalError
from .loop import Episode, EpisodeError, candidate_poses, run_episode

__all__ = [
    "PROFILES",
    "Episode",
    "EpisodeConfig",
    "EpisodeError",
    "Journal",
    "JournalError",
    "Profile",
    "candidate_poses",
    "run_episode",
]
