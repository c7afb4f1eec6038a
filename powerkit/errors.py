"""Errors a user is meant to read: the CLI prints their message without a traceback."""

from __future__ import annotations


class PowerkitError(Exception):
    """Base of every user-facing powerkit error (bad manifest, broken plugin, ...)."""
