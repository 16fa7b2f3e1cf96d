"""Worker processes (arborsplat_ti.process): messages both ways, errors named, nothing outlives a
killed parent."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from arborsplat_ti.process import PARENT_CHECK_S, WorkerProcess


def _echo(inbox, outbox, prefix: str) -> None:
    while (msg := inbox.get()) is not None:
        if msg == "fail":
            raise RuntimeError("asked to fail")
        outbox.put(("echo", f"{prefix}{msg}"))


def _receive(worker: WorkerProcess, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        message = worker.receive(0.2)
        if message is not None:
            return message
    raise AssertionError("no message from the worker")


def test_messages_round_trip_and_an_error_arrives_with_its_traceback():
    worker = WorkerProcess("test-echo", _echo, ("> ",))
    try:
        worker.send("a")
        worker.send("b")
        assert _receive(worker) == ("echo", "> a") and _receive(worker) == ("echo", "> b")
        worker.send("fail")
        kind, text = _receive(worker)
        assert kind == "error" and "RuntimeError: asked to fail" in text and "Traceback" in text
        worker.join(10)
        assert not worker.alive and worker.exitcode == 1
    finally:
        worker.terminate()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:    # a zombie has exited; only its parent (now init) has not reaped it yet
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _kill_and_find_survivors(parent: subprocess.Popen, pids: list[int]) -> list[int]:
    """SIGKILL `parent`, then give its children time to see it gone (the watchdog's period, and
    the kernel's death signal); the ones still alive."""
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    deadline = time.monotonic() + 10 * PARENT_CHECK_S + 5
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def test_children_and_the_resource_tracker_exit_when_the_parent_is_killed():
    parent = textwrap.dedent("""
        import time
        from multiprocessing import resource_tracker
        from arborsplat_ti.process import WorkerProcess
        from tests.test_process import _echo

        if __name__ == "__main__":
            workers = [WorkerProcess(f"test-orphan-{i}", _echo, ("",)) for i in range(2)]
            for w in workers:
                w.send("ready")
            for w in workers:
                while w.receive(0.2) is None:
                    pass
            print(" ".join(str(w.pid) for w in workers), resource_tracker._resource_tracker._pid, flush=True)
            time.sleep(600)
    """)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=repo, stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 3 and all(_alive(p) for p in pids)
        assert not _kill_and_find_survivors(proc, pids), "processes outlived their killed parent"
    finally:
        proc.kill()


def _warn(inbox, outbox) -> None:
    import logging
    while (name := inbox.get()) is not None:
        logging.getLogger(name).warning("from the child: %s", name)
        logging.getLogger(name).info("below the parent's level")
        outbox.put(("done", name))


def test_a_childs_log_records_are_logged_by_the_parent_and_are_not_messages(caplog):
    import logging
    caplog.set_level(logging.WARNING)
    logging.getLogger("tests.quiet").setLevel(logging.ERROR)     # a per-logger level of the parent
    worker = WorkerProcess("test-warn", _warn, ())
    try:
        worker.send("tests.loud")
        worker.send("tests.quiet")
        assert _receive(worker) == ("done", "tests.loud") and _receive(worker) == ("done", "tests.quiet")
    finally:
        worker.terminate()
        logging.getLogger("tests.quiet").setLevel(logging.NOTSET)
    got = [(r.name, r.levelname, r.getMessage()) for r in caplog.records]
    assert got == [("tests.loud", "WARNING", "from the child: tests.loud")]


def _children(pid: int) -> list[int]:
    out = []
    for stat in os.listdir("/proc"):
        if stat.isdigit():
            try:
                with open(f"/proc/{stat}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(stat))
            except (FileNotFoundError, ProcessLookupError):
                continue
    return out


def test_the_generators_workers_exit_when_it_is_killed(tmp_path):
    # the orchard generator renders in a process pool (sim/generate.py); its workers watch their
    # parent as the run's workers do, so a generator killed mid-sequence leaves none rendering on
    parent = textwrap.dedent(f"""
        from arborsplat_ti.sim.generate import generate

        if __name__ == "__main__":
            generate("pear_harvesting", {str(tmp_path / "seq")!r}, frames=3000, val_frames=10, width=64, height=40,
                     progress=False, jobs=2)
    """)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=repo)
    try:
        rgb = tmp_path / "seq" / "train" / "zed_multi"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not (rgb.is_dir() and any(rgb.glob("*/rgb/*"))):
            assert proc.poll() is None, "the generator ended before the test could kill it"
            time.sleep(0.2)
        workers = _children(proc.pid)
        assert len(workers) >= 3 and all(_alive(p) for p in workers)   # two workers, the resource tracker
        assert not _kill_and_find_survivors(proc, workers), "generator workers outlived their killed parent"
    finally:
        proc.kill()


def test_a_command_started_with_ends_with_parent_ends_with_it():
    parent = textwrap.dedent("""
        import subprocess, sys, time
        from arborsplat_ti.process import ends_with_parent

        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], preexec_fn=ends_with_parent)
        print(child.pid, flush=True)
        time.sleep(600)
    """)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", parent], cwd=repo, stdout=subprocess.PIPE, text=True)
    try:
        child = int(proc.stdout.readline())
        assert _alive(child)
        assert not _kill_and_find_survivors(proc, [child]), "the command outlived its killed parent"
    finally:
        proc.kill()
