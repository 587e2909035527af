"""v2x_msgs_py.startup: a SIGINT inside a finalizer prints no traceback; other errors still do."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import gc, sys
from v2x_msgs_py.startup import quiet_interrupts_in_finalizers
quiet_interrupts_in_finalizers()
quiet_interrupts_in_finalizers()  # idempotent: one hook, not two


class Raises:
    def __init__(self, exc):
        self.exc = exc

    def __del__(self):
        raise self.exc


Raises(KeyboardInterrupt())  # what a SIGINT inside rclpy's Future.__del__ raises
gc.collect()
Raises(ValueError("a real bug in a finalizer"))
gc.collect()
print("still running")
"""


@pytest.mark.timeout(60)
def test_interrupt_in_a_finalizer_is_quiet_and_other_errors_are_reported() -> None:
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "still running"
    assert "KeyboardInterrupt" not in proc.stderr, proc.stderr
    # the other unraisable exception goes to the previous hook: printed once, with its traceback
    assert proc.stderr.count("Traceback") == 1, proc.stderr
    assert "ValueError: a real bug in a finalizer" in proc.stderr, proc.stderr


def test_raised_by_interrupt_follows_causes_and_contexts() -> None:
    from v2x_msgs_py.startup import raised_by_interrupt

    def chained(explicit: bool) -> BaseException:
        try:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as ki:
                if explicit:
                    raise SystemError("returned a result with an exception set") from ki
                raise ValueError("during handling")  # noqa: B904 - the implicit context is the subject
        except Exception as exc:
            return exc
        raise AssertionError("unreachable")

    assert raised_by_interrupt(KeyboardInterrupt())
    assert raised_by_interrupt(chained(True)) and raised_by_interrupt(chained(False))
    assert not raised_by_interrupt(ValueError("plain"))
    loop = ValueError("a")
    other = ValueError("b")
    loop.__context__, other.__context__ = other, loop  # a cycle ends the walk
    assert not raised_by_interrupt(loop)


def test_ended_by_interrupt_takes_runtime_errors_only_after_the_context_went_down() -> None:
    """A RuntimeError (RCLError, pybind11's failed conversion of a taken message) is the SIGINT's
    doing once rclpy's handler shut the context down, a genuine failure while it is up; any error
    with a KeyboardInterrupt in its chain is the interrupt's either way; other errors never are."""
    from rclpy._rclpy_pybind11 import RCLError
    from v2x_msgs_py.startup import ended_by_interrupt

    cast = RuntimeError("Unable to convert call argument '0' to Python object")
    assert ended_by_interrupt(cast, context_ok=False) and ended_by_interrupt(RCLError("x"), context_ok=False)
    assert not ended_by_interrupt(cast, context_ok=True) and not ended_by_interrupt(RCLError("x"), context_ok=True)
    assert not ended_by_interrupt(ValueError("a bug"), context_ok=False)
    chained = ValueError("during handling")
    chained.__context__ = KeyboardInterrupt()
    assert ended_by_interrupt(chained, context_ok=True)
