"""The base of every error a user can fix (bad input, bad config, missing plugin).

The CLI prints these as one line naming the file or key and the fix, without a traceback,
and exits with status 2. Anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """An error caused by input or configuration; its message says what to change."""


INTERRUPTED = "interrupted; rerun the same command to resume"  # the line a Ctrl-C prints (exit status 130)


class InterruptWatch:
    """While active (a context manager, in the main thread), remembers in ``seen`` whether a
    SIGINT arrived. A Ctrl-C that lands inside a C call can come out as another exception:
    inside an OpenGL read through ctypes it is ``ctypes.ArgumentError("argument 7:
    KeyboardInterrupt: ")``. So the flag, not the exception's type, says that the user
    interrupted. The signal still raises ``KeyboardInterrupt`` as Python's default does (or
    reaches the handler that was installed before); an ignored SIGINT stays ignored."""

    def __init__(self):
        self.seen = False
        self._previous = None

    def __enter__(self) -> "InterruptWatch":
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            previous = signal.getsignal(signal.SIGINT)
            if previous not in (signal.SIG_IGN, None):
                self._previous = previous
                signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        import signal

        self.seen = True
        if callable(self._previous) and self._previous is not signal.default_int_handler:
            self._previous(signum, frame)
        else:
            raise KeyboardInterrupt

    def __exit__(self, *exc) -> bool:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False


def some_of(items, shown: int = 5, separator: str = ", ") -> str:
    """The first ``shown`` items joined for a message, and how many more: ``"a, b and 3 more"``."""
    items = [str(item) for item in items]
    rest = len(items) - shown
    return separator.join(items[:shown]) + (f" and {rest} more" if rest > 0 else "")
