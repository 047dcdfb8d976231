"""Ctrl-C wherever it lands (svflash.errors.InterruptWatch): inside a C call through ctypes the
signal comes out as ctypes.ArgumentError, which the run must still report as an interrupt."""
import ctypes
import os
import signal

import pytest

from svflash.errors import InterruptWatch


class _SignalDuringConversion:
    """A ctypes argument type whose conversion receives a SIGINT, as an OpenGL call does when
    Ctrl-C lands while its arguments are converted."""

    @classmethod
    def from_param(cls, value):
        os.kill(os.getpid(), signal.SIGINT)
        return ctypes.c_int(value)


def _c_abs():
    function = ctypes.CDLL(None).abs
    function.restype = ctypes.c_int
    return function


def test_a_sigint_inside_a_ctypes_call_is_seen_though_it_arrives_as_argument_error():
    function = _c_abs()
    function.argtypes = [_SignalDuringConversion]
    with InterruptWatch() as watch:
        with pytest.raises(ctypes.ArgumentError, match="KeyboardInterrupt"):
            function(-3)
    assert watch.seen


def test_without_a_signal_nothing_is_seen_and_the_previous_handler_comes_back():
    before = signal.getsignal(signal.SIGINT)
    function = _c_abs()
    function.argtypes = [ctypes.c_int]
    with InterruptWatch() as watch:
        assert signal.getsignal(signal.SIGINT) != before
        assert function(-3) == 3
        with pytest.raises(ctypes.ArgumentError):
            function("not a number")
    assert not watch.seen
    assert signal.getsignal(signal.SIGINT) == before


def test_a_plain_ctrl_c_still_raises_keyboard_interrupt_and_an_ignored_one_stays_ignored():
    with InterruptWatch() as watch:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert watch.seen
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with InterruptWatch() as watch:
            os.kill(os.getpid(), signal.SIGINT)
        assert not watch.seen
    finally:
        signal.signal(signal.SIGINT, previous)


def test_every_command_reports_a_ctrl_c_inside_a_c_call_as_an_interrupt(monkeypatch, capsys):
    """The watch is around every command (svflash.cli.main), not only run's job: a command
    whose OpenGL call receives the Ctrl-C exits 130 with its one line, no traceback; an error
    without a signal still propagates."""
    from svflash import cli

    def interrupted_in_c(arguments):
        function = _c_abs()
        function.argtypes = [_SignalDuringConversion]
        return function(-3)

    def failing(arguments):
        raise RuntimeError("a bug, not an interrupt")

    monkeypatch.setattr(cli, "handler", lambda command: interrupted_in_c)
    assert cli.main(["plugins"]) == 130
    assert capsys.readouterr().err.strip() == "svflash: interrupted"
    monkeypatch.setattr(cli, "handler", lambda command: failing)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["plugins"])
