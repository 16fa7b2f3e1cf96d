"""Worker processes of a run: spawned children that never outlive their parent.

    worker = WorkerProcess("arborsplat-fusion", child_main, (cfg, ...))
    worker.send(message)                  # never blocks: an unbounded queue
    kind, payload = worker.receive(0.2)   # a (kind, payload) tuple, or None when nothing came
    worker.join(30) / worker.terminate()

The child runs `child_main(inbox, outbox, *args)`: it reads messages with `inbox.get()` and
answers with `outbox.put((kind, payload))`. An exception in the child is sent to the parent as
`("error", traceback text)` before the child exits with code 1, so the parent can name it.

Logging: the child's log records at or above the parent's level (at spawn) travel on the same
queue and `receive` hands them to the parent's logger of the same name, so a child's warning
reads like the parent's own (same format, same per-logger levels) and none reaches the parent's
code as a message.

Parent death: a spawned child is re-parented when its parent dies (kill -9 included), and a
queue's reader blocks forever on a parent that is gone. Each child therefore runs a watchdog
thread that exits the process as soon as its parent PID changes (checked every
`PARENT_CHECK_S`). With the children gone, the multiprocessing resource tracker, which lives
while any process holds its pipe, ends too: nothing of a killed run stays behind. The same
watchdog serves other spawned children (`exit_with_parent`: the generator's process pool), and
`ends_with_parent` a command started with subprocess (the route benchmark's mapping run).
"""
from __future__ import annotations

import ctypes
import logging
import logging.handlers
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
import traceback
from typing import Any, Callable

PARENT_CHECK_S = 0.5
_LOG = "log"          # the message kind of a forwarded log record
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def ends_with_parent() -> None:
    """The `preexec_fn` of a `subprocess.Popen` whose child must not outlive this process: the
    kernel sends the child SIGTERM when its parent dies (Linux `prctl(PR_SET_PDEATHSIG)`;
    elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def exit_with_parent(parent_pid: int) -> None:
    """In a spawned child: end this process as soon as its parent `parent_pid` is gone (a watchdog
    thread; also for children this module does not start, e.g. a process pool's workers)."""
    def watch() -> None:
        while True:
            time.sleep(PARENT_CHECK_S)
            if os.getppid() != parent_pid:
                os._exit(3)     # no cleanup: the parent that would read the results is gone
    threading.Thread(target=watch, daemon=True).start()


class _ForwardLogs(logging.handlers.QueueHandler):
    """Child side: each record, its message formatted (`prepare`), as ("log", record)."""

    def enqueue(self, record: logging.LogRecord) -> None:
        self.queue.put((_LOG, record))


def _child(main: Callable, inbox, outbox, parent_pid: int, log_level: int, args: tuple) -> None:
    exit_with_parent(parent_pid)
    root = logging.getLogger()
    root.handlers[:] = [_ForwardLogs(outbox)]
    root.setLevel(log_level)
    try:
        main(inbox, outbox, *args)
    except BaseException:
        outbox.put(("error", traceback.format_exc()))
        outbox.close()
        outbox.join_thread()    # the error reaches the pipe before the process ends
        sys.exit(1)


class WorkerProcess:
    """Parent-side handle of one spawned child (see the module docstring)."""

    def __init__(self, name: str, main: Callable, args: tuple = ()):
        ctx = mp.get_context("spawn")   # a fresh interpreter: Taichi and torch start clean in it
        self._in = ctx.Queue()          # unbounded: send never blocks or drops
        self._out = ctx.Queue()
        self._proc = ctx.Process(target=_child, name=name, daemon=True,
                                 args=(main, self._in, self._out, os.getpid(),
                                       logging.getLogger().getEffectiveLevel(), tuple(args)))
        self._proc.start()
        self.name = name

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def exitcode(self) -> int | None:
        return self._proc.exitcode

    def send(self, message: Any) -> None:
        self._in.put_nowait(message)

    def receive(self, timeout_s: float | None = None) -> tuple[str, Any] | None:
        """The next (kind, payload) from the child; None if none came within `timeout_s`
        (0 or None: do not wait). Log records on the way are logged here (module docstring)."""
        deadline = time.monotonic() + (timeout_s or 0.0)
        while True:
            try:
                wait_s = deadline - time.monotonic()
                message = self._out.get(timeout=wait_s) if wait_s > 0 else self._out.get_nowait()
            except queue.Empty:
                return None
            if message[0] != _LOG:
                return message
            record = message[1]
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)

    def expect(self, timeout_s: float, lost: Callable[[str], Exception], what: str) -> tuple[str, Any] | None:
        """`receive(timeout_s)`, raising `lost("<what> died (exit code N)")` when nothing came and
        the child is gone."""
        message = self.receive(timeout_s)
        if message is None and not self.alive:
            raise lost(f"{what} died (exit code {self.exitcode})")
        return message

    def stop(self, timeout_s: float = 10.0) -> None:
        """End a child that stops on a None message: send it, wait up to `timeout_s`, then terminate."""
        if self.alive:
            self.send(None)
            self.join(timeout_s)
        self.terminate()

    def abandon_input(self) -> None:
        """The child reads no more: stop the input queue's feeder thread from waiting (at exit)
        to flush messages into a pipe nobody empties."""
        self._in.cancel_join_thread()

    def join(self, timeout_s: float) -> None:
        self._proc.join(timeout=timeout_s)

    def close(self) -> None:
        self._in.close()
        self._out.close()

    def terminate(self) -> None:
        """Stop the child now (error paths)."""
        self.abandon_input()
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=10)
