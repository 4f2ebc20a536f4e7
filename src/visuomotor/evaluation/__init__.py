"""Success statistics, episode summaries, attractor analysis, encoder evaluation."""

from visuomotor.evaluation.results import EpisodeResult, success_summary
from visuomotor.evaluation.stats import wilson_interval

__all__ = ["EpisodeResult", "success_summary", "wilson_interval"]
