"""The error every layer of ``swarm`` raises for a mistake the user can fix.

It lives apart from :mod:`swarm.cli` so that library modules (scenarios, the launcher, the
nodes) raise it without importing the command line; :func:`swarm.cli.main` prints it as one
line on stderr and exits with code 2.
"""

from __future__ import annotations

__all__ = ["UsageError"]


class UsageError(Exception):
    """A problem with what the user asked for; printed as one line, exit code 2."""
