"""The base of every error a user can fix (bad input, bad config, missing plugin).

The CLI prints these as one line naming the file or key and the fix, without a traceback,
and exits with status 2. Anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """An error caused by input or configuration; its message says what to change."""


INTERRUPTED = "interrupted; rerun the same command to resume"  # the line a Ctrl-C prints (exit status 130)
