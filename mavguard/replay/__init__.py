"""Replay recorded flights (tlog, MCAP) through the daemon's own detector, offline."""

from .analysis import Track, Truth, metrics, onsets, read_attacker_log, transitions
from .run import Replay, replay
from .source import ReplayError, SourceInfo, events

__all__ = ["Replay", "ReplayError", "SourceInfo", "Track", "Truth", "events", "metrics", "onsets",
           "read_attacker_log", "replay", "transitions"]
