"""Policies: the contract, and (in later modules) the attractor LSTM and its runner."""

from visuomotor.policies.base import Policy

__all__ = ["Policy"]
