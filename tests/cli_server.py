"""`python -m sharpsplat.cli ...` for the bad-input tests, without importing torch each time.

A real subprocess spends ~2-4 s of its life importing torch; the bad-input tests run ~75 of
them, each of which fails within a second of starting. A server process (this file, run as a
script) imports torch once, then forks one child per command: the child takes the command's
working folder, environment and argv, points its stdout/stderr at files, and runs the CLI
module as `python -m` does (`runpy`, `__main__`). The server never runs a torch op, so no
OpenMP threads exist when it forks. What a child cannot see is a warning printed while the
server's modules were imported; tests/test_cli_server.py holds commands' output through the
server equal to a real subprocess's.
"""

from __future__ import annotations

import atexit
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

TIMEOUT_S = 300


def cli_env() -> dict[str, str]:
    """The environment of a user's shell: every warning shown once, no debug tracebacks, no
    redirected cache."""
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    for k in ("SHARPSPLAT_DEBUG", "SHARPSPLAT_CACHE"):
        env.pop(k, None)
    return env


class _Server:
    """One warm server process: one command at a time."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, env=cli_env(),
        )  # fmt: skip

    def run(self, argv: list[str], cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
        with tempfile.TemporaryDirectory() as tmp:
            out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
            req = {"argv": argv, "cwd": str(cwd), "env": env, "out": str(out), "err": str(err)}
            assert self.proc.stdin is not None and self.proc.stdout is not None
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
            reply = self.proc.stdout.readline()
            if not reply:
                raise RuntimeError("the CLI server died")
            code = json.loads(reply)["code"]
            if code is None:
                raise subprocess.TimeoutExpired(["sharpsplat", *argv], TIMEOUT_S)
            return subprocess.CompletedProcess(
                ["sharpsplat", *argv], code, out.read_text(), err.read_text()
            )

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            self.proc.wait(timeout=30)


_pool: queue.Queue[_Server] = queue.Queue()
_all: list[_Server] = []
_lock = threading.Lock()


def run_cli(
    args: list, cwd: Path, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """As `subprocess.run([python, -m, sharpsplat.cli, *args], capture_output=True, text=True,
    cwd=cwd, env=env or cli_env())`; thread-safe (each caller gets a server of its own)."""
    try:
        server = _pool.get_nowait()
    except queue.Empty:
        with _lock:
            server = _Server()
            _all.append(server)
    try:
        return server.run([str(a) for a in args], Path(cwd), env if env is not None else cli_env())
    finally:
        _pool.put(server)


def close_all() -> None:
    while _all:
        _all.pop().close()


atexit.register(close_all)


# --- the server side (this file run as a script) ---


def _child(req: dict) -> None:
    """In the forked child: become `python -m sharpsplat.cli ARGV` in CWD with ENV; never returns."""
    import runpy
    import traceback

    code = 1
    try:
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        for fd, path in ((1, req["out"]), (2, req["err"])):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.close(devnull)
        sys.path[0] = req["cwd"]  # as `python -m` puts the working folder first
        sys.argv = ["sharpsplat", *req["argv"]]
        sys.modules.pop("sharpsplat.cli", None)  # `python -m` runs it fresh, as __main__ only
        try:
            runpy.run_module("sharpsplat.cli", run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:  # the CLI's sys.exit(main()), argparse's exit 2
            if exc.code is None or isinstance(exc.code, int):
                code = exc.code or 0
            else:
                print(exc.code, file=sys.stderr)
        except BaseException:  # an uncaught error: the traceback Python would print
            traceback.print_exc()
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)


def _serve() -> None:
    import signal
    import time

    sys.path.pop(0)  # this file's folder (tests/) must not shadow anything
    # Imported once, here, so that children do not: torch, every verb's module (the parser
    # imports them) and the training loop, which most commands reach. Imports only: no torch op
    # runs before a fork.
    import sharpsplat.train.loop  # noqa: F401
    from sharpsplat.cli import build_parser

    build_parser()

    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            _child(req)
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                code: int | None = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                code = None  # the client raises TimeoutExpired, as subprocess.run does
                break
            time.sleep(0.01)
        sys.stdout.write(json.dumps({"code": code}) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    _serve()
