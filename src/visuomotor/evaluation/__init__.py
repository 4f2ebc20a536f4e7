"""Closed-loop evaluation, success statistics, videos."""

from visuomotor.evaluation.rollout import EpisodeResult, rollout, success_summary
from visuomotor.evaluation.stats import wilson_interval

__all__ = ["EpisodeResult", "rollout", "success_summary", "wilson_interval"]
