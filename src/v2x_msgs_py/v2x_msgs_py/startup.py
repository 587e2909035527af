"""One start-up error path for every executable (docs/reliability.md, "Start-up errors").

A bad ``--ros-args`` (a missing or malformed parameter file, ``-p`` without ``name:=value``, a bad
remapping, an unknown ROS argument), a bad parameter (type, range, unknown name: see
:mod:`v2x_msgs_py.params`) or any other refusal of a node to start ends the executable with ONE
line on stderr naming the file or parameter and the value, and exit code 2; no traceback.

- :func:`init_or_exit` checks the ROS arguments in Python first (so the message can name the
  file and the line), then calls ``rclpy.init``; what rcl itself refuses is condensed to one
  line (rcl's own log line is swallowed).
- :func:`start_node` builds the node and turns a refusal into that one line.
- :class:`ArgumentParser` is argparse with one-line usage errors (exit 2) for the CLIs.
- :func:`quiet_interrupts_in_finalizers` (installed by :func:`init_or_exit`): a SIGINT that
  lands inside a finalizer is not printed as an ignored traceback.
- :func:`serve` runs a started node to its end (the executor loop, the interrupts that end it
  quietly, the clean-up), the same for every node executable.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from .errors import V2xError

T = TypeVar("T")

#: Exit code of every refusal to start (a usage error, as argparse uses).
EXIT_USAGE = 2


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error: ``prog: error: <message> (see prog --help)``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def refuse(prog: str, message: str) -> NoReturn:
    """Print ``prog: refuses to start: message`` (one line) and exit with code 2."""
    text = " ".join(str(message).split())
    print(f"{prog}: refuses to start: {text}", file=sys.stderr, flush=True)
    raise SystemExit(EXIT_USAGE)


# --------------------------------------------------------------------------- ROS arguments
def params_file_problem(path: str) -> str | None:
    """Why ``path`` is not a ROS 2 parameter file (None if it is one): missing, unreadable,
    not YAML, or a section without ``ros__parameters``."""
    import yaml

    p = Path(path)
    if not p.exists():
        return f"parameter file {path} does not exist"
    if not p.is_file():
        return f"parameter file {path} is not a file"
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        return f"parameter file {path} cannot be read: {exc}"
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        return f"parameter file {path} is not valid YAML{where}: {problem}"
    if not isinstance(data, dict) or not data:
        return f"parameter file {path} holds {type(data).__name__} {_short(data)}, expected node sections"
    return _sections_problem(path, data, [])


def _sections_problem(path: str, data: dict[Any, Any], keys: list[str]) -> str | None:
    for key, value in data.items():
        where = ".".join([*keys, str(key)])
        if key == "ros__parameters":
            if not isinstance(value, dict):
                return f"parameter file {path}: {where} is {_short(value)}, expected a mapping of parameters"
            continue
        if not isinstance(value, dict):
            return (
                f"parameter file {path}: {where}={_short(value)} is not under a ros__parameters key "
                "(expected <node>: {ros__parameters: {name: value}})"
            )
        problem = _sections_problem(path, value, [*keys, str(key)])
        if problem:
            return problem
    return None


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_OPTIONS_WITH_VALUE = {"-p", "--param", "-r", "--remap", "--params-file", "--log-level", "--log-config-file",
                       "-e", "--enclave"}  # fmt: skip


def ros_args_problem(argv: Sequence[str]) -> str | None:
    """The first problem of the ``--ros-args`` sections of ``argv`` that this module can name
    (None when it finds none; rcl checks the rest)."""
    inside = False
    i = 0
    args = list(argv)
    while i < len(args):
        a = args[i]
        if a == "--ros-args":
            inside = True
        elif a == "--":
            inside = False
        elif inside and a in _OPTIONS_WITH_VALUE:
            if i + 1 >= len(args) or args[i + 1].startswith("-"):
                return f"ROS argument {a} needs a value"
            value = args[i + 1]
            problem = _option_problem(a, value)
            if problem:
                return problem
            i += 1
        i += 1
    return None


def _option_problem(option: str, value: str) -> str | None:
    if option == "--params-file":
        return params_file_problem(value)
    if option in ("-p", "--param"):
        name, sep, text = value.partition(":=")
        if not sep or not name or not text:
            return f"bad parameter override '{option} {value}': expected {option} name:=value"
        return None
    if option in ("-r", "--remap"):
        return _remap_problem(option, value)
    return None


def _remap_problem(option: str, rule: str) -> str | None:
    src, sep, dst = rule.partition(":=")
    if not sep or not src or not dst:
        return f"bad remapping '{option} {rule}': expected {option} from:=to"
    # An optional node-name prefix: "node:from:=to"
    src_name = src.split(":", 1)[1] if src.count(":") == 1 and not src.startswith("/") else src
    if src_name == "__node" or src_name == "__name":
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", dst):
            return f"bad remapping '{option} {rule}': node name {dst!r} must be letters, digits and _"
        return None
    if src_name == "__ns":
        if not re.fullmatch(r"(/[A-Za-z_][A-Za-z0-9_]*)+|/", dst):
            return f"bad remapping '{option} {rule}': namespace {dst!r} is not of the form /a/b"
        return None
    for side in (src_name, dst):
        if not re.fullmatch(r"~?/?([A-Za-z_{][A-Za-z0-9_{}]*)(/[A-Za-z_{][A-Za-z0-9_{}]*)*|\*\*?|~", side):
            return f"bad remapping '{option} {rule}': {side!r} is not a valid topic name"
    return None


def _condensed(exc: BaseException) -> str:
    """An rcl error message on one line without its source locations."""
    text = " ".join(str(exc).split())
    text = re.sub(r",? at /\S+:\d+", "", text)
    text = text.replace("failed to initialize rcl: ", "")
    return text.strip() or type(exc).__name__


@contextlib.contextmanager
def _stderr_swallowed() -> Iterator[list[str]]:
    """Redirect file descriptor 2 (rcl logs there from C) into a buffer for the duration."""
    sys.stderr.flush()
    saved = os.dup(2)
    captured: list[str] = []
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            captured.append(tmp.read().decode("utf-8", "replace"))


def _interrupt_hook(previous: Callable[[Any], object]) -> Callable[[Any], None]:
    def hook(unraisable: Any) -> None:
        exc_type = getattr(unraisable, "exc_type", None)
        if isinstance(exc_type, type) and issubclass(exc_type, KeyboardInterrupt):
            return
        previous(unraisable)

    hook.v2x_quiet_interrupts = True  # type: ignore[attr-defined]
    return hook


def raised_by_interrupt(exc: BaseException) -> bool:
    """True when a KeyboardInterrupt is in ``exc``'s chain of causes and contexts (``exc``
    itself included).

    A SIGINT that lands inside compiled code (a numba-compiled kernel of the estimator) raises
    KeyboardInterrupt there, and the caller sees a SystemError ("... returned a result with an
    exception set") whose cause is the interrupt. A node that turns every Exception of one input
    into a diagnostic ("never crash on one observation") must stop instead: the user asked it to."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__cause__ if cur.__cause__ is not None else cur.__context__
    return False


def ended_by_interrupt(exc: BaseException, context_ok: bool) -> bool:
    """True when ``exc``, raised while serving, is the interrupt's doing: a KeyboardInterrupt in its
    chain (:func:`raised_by_interrupt`), or a RuntimeError (rclpy's RCLError is one) raised after
    the context went down (``context_ok`` False). rclpy's SIGINT handler shuts the context down
    before Python's handler raises, so a wait or take under way fails: an RCLError, or, when the
    KeyboardInterrupt lands inside the binding's conversion of a taken message, pybind11's
    RuntimeError "Unable to convert call argument '0' to Python object" (seen in v2x-pipeline's
    SIGINT test on a loaded machine, exit 1 instead of a finished bag)."""
    return raised_by_interrupt(exc) or (isinstance(exc, RuntimeError) and not context_ok)


def quiet_interrupts_in_finalizers() -> None:
    """Do not print a KeyboardInterrupt raised inside a finalizer.

    A SIGINT (the way ``v2x-pipeline`` and a terminal stop a node) that arrives while the garbage
    collector runs a finalizer, e.g. ``rclpy.task.Future.__del__``, raises KeyboardInterrupt
    inside it; Python cannot propagate it from there and prints "Exception ignored in ...
    Traceback ... KeyboardInterrupt" on stderr. The interrupt has done its work already: rclpy's
    signal handler shut the context down before Python's handler raised, so the node's spin ends
    and the node stops cleanly. Every other unraisable exception is reported as before (by the
    hook that was installed). Idempotent."""
    if getattr(sys.unraisablehook, "v2x_quiet_interrupts", False):
        return
    sys.unraisablehook = _interrupt_hook(sys.unraisablehook)


def init_or_exit(prog: str, args: Sequence[str] | None = None) -> None:
    """``rclpy.init(args=args)``, or one line and exit 2 when the ROS arguments are bad; installs
    :func:`quiet_interrupts_in_finalizers`."""
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError, UnknownROSArgsError

    argv = list(sys.argv if args is None else args)
    problem = ros_args_problem(argv)
    if problem:
        refuse(prog, problem)
    failure: str | None = None
    with _stderr_swallowed() as log:
        try:
            rclpy.init(args=argv)
        except UnknownROSArgsError as exc:
            failure = f"unknown ROS argument(s) {exc}"
        except (RCLError, RuntimeError, ValueError) as exc:
            failure = _condensed(exc)
    if failure is not None:
        refuse(prog, failure)
    if log and log[0]:
        sys.stderr.write(log[0])
    quiet_interrupts_in_finalizers()


def start_node(prog: str, factory: Callable[[], T]) -> T:
    """``factory()`` (a node constructor), or one line and exit 2 when the node refuses to
    start (a V2xError naming the parameter, an rclpy parameter or name error, an OS error)."""
    import rclpy
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.exceptions import NameValidationException, ParameterException

    try:
        return factory()
    except (V2xError, ParameterException, NameValidationException, RCLError, OSError) as exc:
        message = str(exc) if isinstance(exc, V2xError) else f"{type(exc).__name__}: {_condensed(exc)}"
        if rclpy.ok():
            rclpy.shutdown()
        refuse(prog, message)


def serve(
    node: Any,
    done: Callable[[], bool] | None = None,
    *,
    linger_s: float = 0.0,
    on_exit: Callable[[], None] | None = None,
) -> None:
    """Serve ``node`` on a SingleThreadedExecutor until ``done()`` is true or the context shuts
    down (rclpy's SIGINT handler), then ``linger_s`` more seconds so that reliable subscribers
    take the last messages; then ``on_exit()`` (however serving ended), destroy the node and
    shut rclpy down. KeyboardInterrupt, ExternalShutdownException and an error the interrupt
    caused (:func:`ended_by_interrupt`) end it quietly; any other error propagates after the
    clean-up."""
    import time

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while rclpy.ok() and not (done is not None and done()):
            executor.spin_once(timeout_sec=0.1)
        end = time.monotonic() + linger_s
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not ended_by_interrupt(exc, rclpy.ok()):  # a genuine failure, not the SIGINT's doing
            raise
    finally:
        if on_exit is not None:
            on_exit()
        executor.remove_node(node)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


__all__ = [
    "EXIT_USAGE",
    "ArgumentParser",
    "ended_by_interrupt",
    "init_or_exit",
    "params_file_problem",
    "quiet_interrupts_in_finalizers",
    "refuse",
    "ros_args_problem",
    "serve",
    "start_node",
]
