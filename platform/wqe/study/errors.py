"""The study layer's errors: each message is one line that the CLI prints as it is."""

from __future__ import annotations


class QueueError(RuntimeError):
    """A queue operation cannot proceed; the message is one line."""


class TuningError(QueueError):
    """A tuning study cannot proceed as asked; the message is one line."""


class LeaseLost(RuntimeError):
    """Another process holds what this one leased (our lease ran out meanwhile): stop without writing."""
