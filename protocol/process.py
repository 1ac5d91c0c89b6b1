"""A node as a process: its port on the real bus (`ZmqPort`), signals, and `main`, the
process contract of ``torquematch run NODE``.

``main`` takes ``[--name N] [--namespace NS] [--param key=value ...] [--remap /from:=/to
...] [--bus PUB,SUB] [--exit-with-parent[=PID]]``; a bad option or parameter exits 2 with
one line on stderr. SIGINT and SIGTERM handlers are installed explicitly, so a node
started with SIGINT ignored (a background job of a script, ``nohup``) still stops, with
exit 0, once its callbacks return.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import signal
import socket
import sys
import time
import types
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NoReturn

import zmq

from protocol.bus import Publisher, Subscriber
from protocol.codec import DEFAULT_LIMITS, Limits
from protocol.endpoints import BusEndpoints, BusError
from protocol.logs import configure_logging
from protocol.messages import Message
from protocol.node import Node, qualified_name
from protocol.params import build_config, parameters_help, parse_param, parse_remap

__all__ = ["ZmqPort", "exit_quickly", "install_stop_handlers", "main",
           "swallowed_interrupts_silenced"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
RESPAWN_VARIABLE = "TORQUEMATCH_RESPAWN"
"""Set to 1 by the launcher in a node process that replaces one that died."""


def is_respawn() -> bool:
    """Whether this process was started by the launcher to replace a node that died (the
    rest of its graph then already runs)."""
    return os.environ.get(RESPAWN_VARIABLE) == "1"


class ZmqPort:
    """A node's connection to the real bus: a `Publisher` and a `Subscriber` in a ZeroMQ
    context of their own, plus a wake-up socket pair that `wake` and signal handlers
    (``signal.set_wakeup_fd``) write to.
    """

    def __init__(self, endpoints: BusEndpoints, *, source: str,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self._context: zmq.Context[Any] = zmq.Context()
        try:
            self._publisher = Publisher(endpoints, source=source, context=self._context,
                                        limits=limits)
            self._subscriber = Subscriber(endpoints, context=self._context, limits=limits)
        except BaseException:
            self._context.destroy(0)
            raise
        self._wake_read, self._wake_write = socket.socketpair()
        self._wake_read.setblocking(False)
        self._wake_write.setblocking(False)
        self._poller = zmq.Poller()
        self._poller.register(self._subscriber.socket, zmq.POLLIN)
        self._poller.register(self._wake_read.fileno(), zmq.POLLIN)

    @property
    def wakeup_fd(self) -> int:
        """The fd to pass to ``signal.set_wakeup_fd``."""
        return self._wake_write.fileno()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def attach(self, name: str) -> None:
        self._publisher.source = name

    def subscribe(self, topic: str) -> None:
        self._subscriber.subscribe(topic)

    def publish(self, topic: str, msg: Message) -> int:
        return self._publisher.publish(topic, msg)

    def receive(self) -> list[Any] | None:
        return self._subscriber.receive_bus()

    def wait(self, timeout_ns: int) -> None:
        """Poll the sockets for all but the last millisecond or so (poll timeouts are whole
        milliseconds and overshoot), then sleep the rest precisely (no spinning)."""
        if timeout_ns <= 0:
            return
        end = time.monotonic_ns() + timeout_ns
        whole_ms = timeout_ns // 1_000_000 - 1
        if whole_ms > 0:
            events = self._poller.poll(whole_ms)
            if events:
                self._drain_wake()
                return
        rest = end - time.monotonic_ns()
        if rest > 0:
            time.sleep(rest / 1e9)

    def _drain_wake(self) -> None:
        try:
            while self._wake_read.recv(4096):
                pass
        except BlockingIOError:
            pass

    def wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_write.send(b"\0")

    def close(self) -> None:
        """Close the sockets, first delivering what is still queued to publish (what
        `Node.teardown` flushed, the last heartbeat) for up to
        `protocol.bus.PUBLISHER_LINGER_MS`: ZeroMQ sends from a thread of its own, which
        the end of the process would cut short."""
        self._publisher.close()
        self._subscriber.close()
        self._context.term()
        self._wake_read.close()
        self._wake_write.close()


def exit_quickly(code: int) -> NoReturn:
    """End the process with ``code`` once its work is done: run the `atexit` handlers
    (logging's flush among them), flush the standard streams, then `os._exit`, skipping
    the interpreter's teardown of every module and object.

    That teardown is mostly garbage collection over what scipy, numba and MuJoCo loaded:
    0.2-0.7 s of CPU for a node, over a second when a graph's nodes stop together on two
    cores, which is past the launcher's grace. What it would still do is lost: buffers of
    files left open, and threads still running are ended where they are, so a caller
    closes its files and stops its threads first (a node does so in `Node.teardown`).
    """
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(code)


def install_stop_handlers(stop: Callable[[int], None]) -> dict[int, Any]:
    """Call ``stop(signum)`` on SIGINT and SIGTERM, whatever this process inherited
    (SIGINT is ignored in background jobs of scripts); returns the previous handlers."""
    previous: dict[int, Any] = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}

    def on_signal(signum: int, frame: types.FrameType | None) -> None:
        stop(signum)

    for sig in STOP_SIGNALS:
        signal.signal(sig, on_signal)
    return previous


@contextlib.contextmanager
def swallowed_interrupts_silenced() -> Iterator[None]:
    """In the block, a ``KeyboardInterrupt`` that Python cannot raise (it came in a
    destructor, e.g. a ``zmq.Frame`` freed in a receive) is dropped silently instead of
    printed as a traceback; the stop handler has already recorded the stop. Cython prints
    such an exception twice: through ``sys.excepthook`` (``PyErr_PrintEx``) and then as
    "Exception ignored" (``sys.unraisablehook``), so both hooks drop it. Other exceptions
    still go to the previous hooks. (In the block no exception reaches ``sys.excepthook``
    by being uncaught: it would leave the block first.)"""
    previous_unraisable, previous_except = sys.unraisablehook, sys.excepthook

    def unraisable_hook(unraisable: Any) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous_unraisable(unraisable)

    def except_hook(kind: type[BaseException], value: BaseException,
                    traceback: types.TracebackType | None) -> None:
        if not issubclass(kind, KeyboardInterrupt):
            previous_except(kind, value, traceback)

    sys.unraisablehook, sys.excepthook = unraisable_hook, except_hook
    try:
        yield
    finally:
        sys.unraisablehook, sys.excepthook = previous_unraisable, previous_except


def _package_name(node_class: type[Node]) -> str:
    parts = node_class.__module__.split(".")
    return parts[1] if len(parts) >= 3 and parts[0] == "nodes" else node_class.NAME


def _parser(prog: str, config_class: type[Any]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Run one torquematch node.",
                                     epilog=parameters_help(config_class),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", help="node name (default: the node's own)")
    parser.add_argument("--namespace", default="", help="namespace for relative topics")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="set a parameter (YAML scalar); repeatable")
    parser.add_argument("--remap", action="append", default=[], metavar="/FROM:=/TO",
                        help="rename a topic; repeatable")
    parser.add_argument("--bus", metavar="PUB,SUB[,curve=DIR]",
                        help="bus endpoints (default: $TORQUEMATCH_BUS or loopback)")
    parser.add_argument("--exit-with-parent", nargs="?", type=_pid, const=0, metavar="PID",
                        help="stop when the parent process goes away (with PID: when PID, "
                             "which should be the parent, is no longer the parent); the "
                             "launch engine passes its pid")
    return parser


def _pid(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a process id, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a process id >= 1, got {value}")
    return value


def _fail(prog: str, code: int, text: str) -> int:
    print(f"{prog}: error: {text}", file=sys.stderr)
    return code


class _Stop:
    """The stop handler of a node process: before the node exists a signal ends the
    start-up (KeyboardInterrupt), then it asks the loop to stop, and a second one while
    stopping interrupts whatever is running. A signal before the node exists is also
    remembered (``requested``): a destructor running when it came swallows the
    ``KeyboardInterrupt``, and the node is then stopped as soon as it exists."""

    def __init__(self) -> None:
        self.node: Node | None = None
        self.requested = False

    def __call__(self, signum: int) -> None:
        node = self.node
        if node is None or node.stopping:
            self.requested = True
            raise KeyboardInterrupt
        node.log.info("stopping on %s", signal.Signals(signum).name)
        node.request_stop()


def main(node_class: type[Node], argv: Sequence[str] | None = None) -> int:
    """Run ``node_class`` as a process under the process contract; returns the exit code.

    0 after a stop by SIGINT/SIGTERM (or the node finishing `run`), 2 for bad options or
    parameters, 1 when the node cannot start (its `setup` raising `ValueError` or
    `OSError`, the bus failing) or dies of an unexpected exception (logged), 130 when a
    signal came during start-up or a second one while stopping.
    """
    prog = f"torquematch run {_package_name(node_class)}"
    parser = _parser(prog, node_class.Config)
    args = parser.parse_args(sys.argv[1:] if argv is None else list(argv))
    configure_logging()
    stop = _Stop()
    previous = install_stop_handlers(stop)
    try:
        with swallowed_interrupts_silenced():
            return _start(node_class, args, prog, stop)
    except KeyboardInterrupt:
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _start(node_class: type[Node], args: argparse.Namespace, prog: str, stop: _Stop) -> int:
    try:
        params = dict(parse_param(text) for text in args.param)
        remaps = dict(parse_remap(text) for text in args.remap)
        config = build_config(node_class.Config, params, node=prog.removeprefix(
            "torquematch run "))
        endpoints = (BusEndpoints.parse(args.bus) if args.bus is not None
                     else BusEndpoints.from_environment())
    except ValueError as exc:
        return _fail(prog, 2, str(exc))
    name = args.name or node_class.NAME
    try:
        port = ZmqPort(endpoints, source=qualified_name(name, args.namespace))
    except (ValueError, BusError) as exc:
        return _fail(prog, 2 if isinstance(exc, ValueError) else 1, str(exc))
    try:
        node = node_class(config, port=port, name=name, namespace=args.namespace,
                          remaps=remaps)
    except (ValueError, TypeError) as exc:
        port.close()
        return _fail(prog, 2, str(exc))
    except BaseException:
        port.close()
        raise
    if args.exit_with_parent is not None:
        node.stop_with_parent(args.exit_with_parent or os.getppid())
    old_fd = signal.set_wakeup_fd(port.wakeup_fd, warn_on_full_buffer=False)
    stop.node = node
    if stop.requested:  # a stop whose KeyboardInterrupt was swallowed during start-up
        node.request_stop()
    try:
        try:
            node.start()
        except (ValueError, OSError, BusError) as exc:
            port.close()
            return _fail(prog, 1, str(exc))
        try:
            node.run()
        finally:
            node.shutdown()
    except KeyboardInterrupt:
        return 130
    except Exception:
        node.log.exception("node died")
        return 1
    finally:
        signal.set_wakeup_fd(old_fd)
    return 0
