"""The base of every error a user can fix (bad input, bad config, missing plugin).

The CLI prints these as one line naming the file or key and the fix, without a traceback,
and exits with status 2. Anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """An error caused by input or configuration; its message says what to change."""


INTERRUPTED = "interrupted; rerun the same command to resume"  # the line a Ctrl-C prints (exit status 130)


def some_of(items, shown: int = 5, separator: str = ", ") -> str:
    """The first ``shown`` items joined for a message, and how many more: ``"a, b and 3 more"``."""
    items = [str(item) for item in items]
    rest = len(items) - shown
    return separator.join(items[:shown]) + (f" and {rest} more" if rest > 0 else "")
