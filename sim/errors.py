"""The user-error base class of every ecd layer.

Every problem with a user's data or options is raised as a `UserError` (or a subclass: the
pipeline's `InputError` adds the file, record and feature it concerns); the CLI prints
`error: <one line>` and exits with code 2 without a traceback. Anything else is a bug.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad user input (an option, a configuration, a file). The message is a single line."""

    def one_line(self) -> str:
        return str(self).replace("\n", " ")
