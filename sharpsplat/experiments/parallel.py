"""Several runs of a comparison at once, each in its own process (``compare --jobs N``).

On a CPU one training run does not scale well across cores (two threads gave 1.18x one thread
on the town, bench_train.py, idle machine), so two runs side by side with one thread each finish
sooner than the same two one after the other with two threads each (benchmarks/bench_jobs.py). Each worker process trains
its run and evaluates it (the same ``ensure_run`` / ``ensure_eval`` as the sequential path); the
parent shows one progress bar over all of them and then reads the finished evaluations back.

A run's numbers depend on its thread count in the last bits (the rasterizer's backward sums per
thread), so a run trained by N jobs equals the same run trained alone with the same threads
(tested), not necessarily one trained alone with all cores.

Crash safety as for one run: Ctrl-C or SIGTERM to the parent is passed on as one SIGTERM to each
worker (in its own process group, so the terminal's SIGINT does not reach it twice), which saves
its checkpoint; the workers also get SIGTERM when the parent dies, even by SIGKILL (Linux
``PR_SET_PDEATHSIG``), so no orphan trains on, and re-running the same compare resumes.

Workers start with multiprocessing's "spawn" (no fork of a process holding OpenMP threads): a
script calling ``compare`` with ``jobs != 1`` needs the usual ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sharpsplat.train.loop import last_logged_step

# Errors a worker reports by type so the CLI's one-line handling applies to them unchanged.
_ERRORS: dict[str, type[BaseException]] = {
    e.__name__: e for e in (ValueError, FileNotFoundError, RuntimeError, OSError)
}


@dataclass(frozen=True)
class RunTask:
    """One run of a comparison: train ``cfg`` (or resume it) and evaluate it at ``eval_steps``."""

    label: str  # what the run is called in the log, e.g. "SharpSplat λ=0.01, seed 2"
    cfg: Any  # TrainConfig
    eval_steps: tuple[int, ...]
    compare_config: Any  # CompareConfig (backend, device, LPIPS for the evaluations)
    edges: str | None  # the comparison's edge cache (edge_loss for every method)


def resolve_jobs(jobs: int, pending: int, device: str, cores: int) -> tuple[int, int]:
    """(processes, threads per process) for ``pending`` runs.

    ``jobs`` 0 means one per core on a CPU and 1 on a GPU (runs there would share one device);
    never more processes than pending runs or cores (threads are ``cores // processes``, at
    least 1)."""
    if jobs < 0:
        raise ValueError(f"--jobs must be >= 0, got {jobs}")
    if jobs == 0:
        jobs = 1 if device.startswith("cuda") else cores
    n = max(1, min(jobs, pending, max(cores, 1)))
    return n, max(1, cores // n)


def _die_with_parent(parent: int) -> None:
    """SIGTERM this process when ``parent`` dies (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _worker(task: RunTask, threads: int, parent: int, conn: Any) -> None:
    """Child process: the run's training and evaluations; reports ("ok",) or the error."""
    # Its own process group: a Ctrl-C in the terminal reaches the parent only, which passes
    # one SIGTERM on (two signals would mean "stop now, no checkpoint" to the trainer).
    os.setpgrp()
    _die_with_parent(parent)
    try:
        import torch

        torch.set_num_threads(threads)
        from sharpsplat.experiments.runs import ensure_eval, ensure_run
        from sharpsplat.scene import load_scene

        cfg = replace(task.cfg, progress=False)  # the parent draws the one progress bar
        cc = replace(task.compare_config, progress=False)
        scene = load_scene(cfg.data, downscale=cfg.downscale, test_every=cfg.test_every)
        run = ensure_run(cfg, scene)
        for it in task.eval_steps:
            ensure_eval(run, it, scene, cc, Path(task.edges) if task.edges else None)
        msg = ("ok", "", "")
    except KeyboardInterrupt:  # TrainingInterrupted: the checkpoint is saved
        msg = ("interrupted", "", "")
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the parent
        msg = ("error", type(exc).__name__, str(exc) or traceback.format_exc())
    try:
        conn.send(msg)
    except OSError:  # the parent is gone (killed): its re-run reads the run folder instead
        pass
    finally:
        conn.close()


def run_parallel(
    tasks: Sequence[RunTask],
    jobs: int,
    threads: int,
    *,
    progress: bool = True,
    log: Callable[[str], Any] = print,
) -> None:
    """Trains and evaluates ``tasks`` in ``jobs`` worker processes of ``threads`` threads each.

    Returns when all finished. Raises the first worker's error (its type when it is one the CLI
    reports in one line, else RuntimeError) after the other workers saved their checkpoints;
    KeyboardInterrupt after Ctrl-C / SIGTERM once every worker has saved its own.
    """
    ctx = mp.get_context("spawn")  # no fork of a process holding OpenMP threads
    queue = list(tasks)
    running: dict[Any, tuple[RunTask, Any]] = {}  # process -> (task, parent's pipe end)
    total = sum(t.cfg.iterations for t in tasks)
    bar = tqdm(total=total, disable=not progress, unit="it", dynamic_ncols=True,
               desc=f"{len(tasks)} runs, {jobs} at once")  # fmt: skip
    failure: tuple[str, str] | None = None
    interrupted = False
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()  # signals are the main's
    if main:
        for sig in previous:
            signal.signal(sig, on_signal)
    try:
        while queue or running:
            while queue and len(running) < jobs and failure is None and not interrupted:
                task = queue.pop(0)
                here, there = ctx.Pipe(duplex=False)
                p = ctx.Process(target=_worker, args=(task, threads, os.getpid(), there),
                                name=f"sharpsplat-run-{Path(task.cfg.out).name}")  # fmt: skip
                p.start()
                there.close()
                running[p] = (task, here)
            if failure is not None or interrupted:
                queue.clear()
            try:
                time.sleep(0.5)
                for p in [p for p in running if not p.is_alive()]:
                    task, here = running.pop(p)
                    p.join()
                    try:  # nothing sent: killed by a signal outside the trainer's handlers
                        msg = here.recv() if here.poll() else ("killed", "", "")
                    except EOFError:
                        msg = ("killed", "", "")
                    here.close()
                    if msg[0] == "interrupted":
                        interrupted = True
                    elif msg[0] == "ok" or failure is not None or interrupted:
                        pass  # a worker stopped by us after the first failure or Ctrl-C
                    else:
                        why = msg[2] or f"its process ended with exit code {p.exitcode}"
                        failure = (msg[1] or "RuntimeError", f"{task.label}: {why}")
                        for q in running:  # the others save their checkpoints and stop
                            q.terminate()
                done = sum(min(last_logged_step(t.cfg.out), t.cfg.iterations) for t in tasks)
                if done > bar.n:
                    bar.update(done - bar.n)
            except KeyboardInterrupt:  # passed on: each worker saves its checkpoint and stops
                interrupted = True  # (a second Ctrl-C: they stop at once, as one run does)
                for q in running:
                    q.terminate()
    finally:
        bar.close()
        if main:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        for p in running:  # only after an exception in this loop itself
            p.terminate()
            p.join()
    if failure is not None:
        raise _ERRORS.get(failure[0], RuntimeError)(failure[1])
    if interrupted:
        log("stopped: the runs saved their checkpoints; run the same command again to continue")
        raise KeyboardInterrupt


def cores() -> int:
    """The threads this process would use (torch's count; honours OMP_NUM_THREADS)."""
    import torch

    return int(torch.get_num_threads())
