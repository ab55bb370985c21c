"""The worlds of a vector env sharded over worker processes that step in parallel on shared memory.

:class:`ShardedBatch` has the interface of :class:`~.batch.Batch`. World ``i`` lives in the worker
whose contiguous shard holds it, as a :class:`~.batch.Batch` of its own, so each world computes
exactly what it computes in one process: results are bit-identical for every number of workers.
Per step the parent checks the actions, writes them into one shared-memory block, wakes every
worker and waits; each worker steps its worlds and writes their observations,
rewards, costs and flags into its rows of the block, and sends back only the reports (and, under
SAME_STEP, the last observations) of the worlds whose episode ended.

The workers are fresh interpreters (``python -c``, the parent's ``sys.path``) talking over a socket
pair, not ``multiprocessing`` children: nothing of the user's main module runs again in them, so a
script needs no ``if __name__ == "__main__"`` guard and notebooks work. A worker that dies makes
the parent raise :class:`WorkerError` and shut the others down; a worker whose parent dies sees
its socket close and exits.

A step wakes each worker through an eventfd of its own where the platform has them (Linux). A
write to a socket wakes its reader as the writer's successor on the writer's core, which holds
the parent back from waking the next worker for up to a millisecond; an eventfd's wake-up sends
the worker to an idle core instead. Elsewhere the step goes over the socket like every command.
The workers run under Linux's ``SCHED_BATCH`` policy: a woken worker that would still preempt the
parent (the eventfd write took 0.48 ms on average at B = 1024 with 2 workers on 2 cores, the
parent preempted by the worker it had just woken) waits for the parent's time slice instead, so
every worker starts its step at once. The policy changes when a process runs, never what it
computes.

Each worker runs NumPy's BLAS on one thread (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and
``MKL_NUM_THREADS`` set to 1 in its environment, unless the user has set them), so that P workers
are P threads of work on the cores rather than P pools of BLAS threads besides them. A matrix
product's entries do not depend on how many threads compute them: the numbers are the same.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
import traceback
import weakref
from multiprocessing import resource_tracker, shared_memory
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

from ..sim.actions import ActionCheck
from .batch import Batch, BatchStep, Closable, EpisodeRules, reset_mask, world_seeds
from ..sim.core import EnvSettings, check_observation_size, env_and_drone, state_bounds
from ..sim.report import MissionReport
from ..sim.task import settings_bounds, waypoint_actions
from ..sim.checks import check_count

__all__ = ["MAX_WORKERS", "ShardedBatch", "WorkerError", "make_batch", "shard_bounds"]

_ALIGN = 64
MAX_WORKERS = 1024
JOIN_TIMEOUT_S = 5.0


class WorkerError(RuntimeError):
    """A worker process of a vector env died; the vector env is closed."""


def shard_bounds(num_envs: int, num_workers: int) -> list[tuple[int, int]]:
    """Contiguous ``(lo, hi)`` shards of ``num_envs`` worlds over ``num_workers`` workers, the
    first ``num_envs % num_workers`` one world larger."""
    base, extra = divmod(num_envs, num_workers)
    bounds, lo = [], 0
    for k in range(num_workers):
        hi = lo + base + (k < extra)
        bounds.append((lo, hi))
        lo = hi
    return bounds


def _specs(settings: EnvSettings, b: int) -> dict[str, tuple[tuple[int, ...], str]]:
    n = settings.n_drones
    dim = settings_bounds(settings)[0].shape[0]
    actions = ((b, n, 2), "f8") if settings.action_mode == "velocity" else ((b, n), "i8")
    specs = {"obs": ((b, n, dim), "f4"), "actions": actions, "rewards": ((b, n), "f8"), "team": ((b,), "f8"),
             "costs": ((b, n), "f8")}
    for flag in ("active", "terminated", "truncated", "stepped", "ended", "restarted"):
        specs[flag] = ((b,), "?")
    return specs


class _Shared:
    """Named arrays in one shared-memory block (created, or attached by name)."""

    def __init__(self, specs: dict, name: str | None = None) -> None:
        offsets, size = {}, 0
        for key, (shape, dtype) in specs.items():
            offsets[key] = size
            size += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // _ALIGN) * _ALIGN
        self.owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=self.owner, size=max(size, _ALIGN))
        if not self.owner:  # attached: the block is the parent's to free, not this process's tracker's
            resource_tracker.unregister(self.shm._name, "shared_memory")
        self.arrays = {key: np.ndarray(shape, dtype, buffer=self.shm.buf, offset=offsets[key])
                       for key, (shape, dtype) in specs.items()}

    def close(self) -> None:
        self.arrays = {}
        try:
            self.shm.close()
            if self.owner:
                self.shm.unlink()
        except (BufferError, FileNotFoundError):
            pass


_BOOT = ("import json, os, sys; sys.path[:0] = json.loads(os.environ['MSET_WORKER_PATH']); "
         "from mset_env.envs.workers import _main; _main(int(sys.argv[1]), int(sys.argv[2]))")
_EVENTFD = hasattr(os, "eventfd")  # a step's wake-up through an eventfd (Linux), else the socket
_ONE_THREAD = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _main(fd: int, go: int) -> None:
    """A worker process: its first message says what to build, then it serves commands (``go``:
    the eventfd that starts a step, -1 for none)."""
    conn = Connection(fd)
    _batch_scheduling()
    try:
        args = conn.recv()
    except (EOFError, OSError, KeyboardInterrupt):  # the parent is gone, or stopped us
        return
    except Exception as exc:  # the settings do not unpickle here: tell the parent why
        conn.send(("error", RuntimeError(
            f"a worker process could not load the env's settings ({type(exc).__name__}: {exc}); worker "
            f"processes are fresh interpreters, where classes defined in __main__ or in a notebook do not "
            f"exist: define them in an importable module, or use num_workers=1"), traceback.format_exc()))
        return
    try:
        _work(conn, go, *args)
    except (EOFError, OSError, KeyboardInterrupt):
        pass


def _batch_scheduling() -> None:
    """Schedule this worker as the CPU-bound batch process it is (Linux's ``SCHED_BATCH``, which
    any user may choose): a batch process that wakes up does not preempt the process that woke it,
    so the parent wakes every worker of a step before any of them takes its core. Where the
    policy does not exist the worker keeps the default one."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _commands(conn: Connection, go: int):
    """``(command, args)`` as they come: ``("step", ())`` for each wake-up on ``go``, the others
    from the socket (a step first when both are ready: it was sent first)."""
    if go < 0:
        while True:
            yield conn.recv()
    poller = select.poll()
    poller.register(conn.fileno(), select.POLLIN)
    poller.register(go, select.POLLIN)
    while True:
        ready = {fd for fd, _ in poller.poll()}
        if go in ready:
            os.eventfd_read(go)
            yield "step", ()
        elif ready:
            yield conn.recv()  # a command, or EOFError when the parent is gone


def _work(conn, go: int, settings: EnvSettings, lo: int, hi: int, mode: str, render: bool, name: str,
          specs: dict) -> None:
    """A worker's loop: its shard of the worlds as a :class:`Batch`, commands from the parent."""
    shared = _Shared(specs, name)
    rows = {key: arr[lo:hi] for key, arr in shared.arrays.items()}
    try:
        batch = Batch(settings, hi - lo, mode, render, label=lambda w, i: env_and_drone(lo + w, i))
    except Exception as exc:  # the parent checked the settings; anything else is reported
        conn.send(("error", exc, traceback.format_exc()))
        shared.close()
        return
    commands = _commands(conn, go)
    try:
        while True:
            try:
                command, args = next(commands)
            except (EOFError, OSError):  # the parent is gone
                return
            try:
                if command == "close":
                    conn.send(("ok", None))
                    return
                conn.send(("ok", _serve(batch, rows, lo, command, args)))
            except Exception as exc:
                conn.send(("error", exc, traceback.format_exc()))
    finally:
        rows.clear()
        shared.close()


def _serve(batch: Batch, rows: dict, lo: int, command: str, args: tuple) -> Any:
    if command == "step":
        step = batch.step(rows["actions"].copy(), rows["active"].copy())
        for key in ("obs", "rewards", "team", "costs", "terminated", "truncated", "stepped", "ended", "restarted"):
            rows[key][...] = getattr(step, key)
        return {lo + w: r for w, r in step.reports.items()}, step.final_obs
    if command == "reset":
        seeds, mask = args
        batch.reset_worlds(seeds, mask)
        rows["obs"][...] = batch.observe()
        return None
    if command == "ping":
        return None
    if command in ("state", "team_return"):
        value = getattr(batch, command)
        return value() if callable(value) else value
    if command in ("report", "mission_start", "frame"):
        return getattr(batch, command)(*args)
    raise ValueError(f"unknown worker command {command!r}")


def _shut_down(procs: list, conns: list, shared: _Shared, go: list) -> None:
    """Stop the workers (asking first, then terminating), free the shared memory and the eventfds."""
    for conn, proc in zip(conns, procs):
        if proc.poll() is None:
            try:
                conn.send(("close", ()))
            except (OSError, ValueError):
                pass
    deadline = time.monotonic() + JOIN_TIMEOUT_S  # one deadline for all of them
    for proc in procs:
        try:
            proc.wait(max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for conn in conns:
        conn.close()
    for fd in go:
        os.close(fd)
    go.clear()
    shared.close()


def _start_worker(args: tuple, go: int) -> tuple[subprocess.Popen, Connection]:
    mine, theirs = socket.socketpair()
    env = {**os.environ, "MSET_WORKER_PATH": json.dumps([p for p in sys.path if isinstance(p, str)])}
    for var in _ONE_THREAD:  # unless the user chose: one BLAS thread per worker (see the module docstring)
        env.setdefault(var, "1")
    fds = [theirs.fileno()] + ([go] if go >= 0 else [])
    try:
        proc = subprocess.Popen([sys.executable, "-c", _BOOT, str(theirs.fileno()), str(go)], pass_fds=fds,
                                env=env, stdin=subprocess.DEVNULL)
    except BaseException:
        mine.close()
        raise
    finally:
        theirs.close()
    conn = Connection(mine.detach())
    conn.send(args)
    return proc, conn


class ShardedBatch(Closable):
    """``B`` worlds over ``num_workers`` worker processes (at most one per world), with the
    interface and the numbers of :class:`~.batch.Batch`."""

    def __init__(self, settings: EnvSettings, num_envs: int, autoreset_mode: str = "NextStep",
                 render: bool = False, num_workers: int = 2, label=env_and_drone) -> None:
        b = check_count("num_envs", num_envs, 1)
        check_observation_size(b, settings)
        self.rules = EpisodeRules(b, autoreset_mode)
        self.settings, self.num_envs, self.n = settings, b, settings.n_drones
        self.agents = [f"drone_{i}" for i in range(self.n)]
        self.autoreset_mode = autoreset_mode
        self.check_actions = ActionCheck(b, self.n, settings.action_mode, waypoint_actions(settings), label)
        self.bounds = shard_bounds(b, min(check_count("num_workers", num_workers, 1), b))
        self._owner = np.repeat(np.arange(len(self.bounds)), [hi - lo for lo, hi in self.bounds])
        self._started = np.zeros(b, bool)
        self.tick = 0
        specs = _specs(settings, b)
        self._shared = _Shared(specs)
        self._arrays = self._shared.arrays
        self._procs: list[subprocess.Popen] = []
        self._conns: list[Connection] = []
        self._go: list[int] = []  # each worker's eventfd that starts a step
        self._finalizer = weakref.finalize(self, _shut_down, self._procs, self._conns, self._shared, self._go)
        for lo, hi in self.bounds:
            go = os.eventfd(0, os.EFD_CLOEXEC) if _EVENTFD else -1
            if go >= 0:
                self._go.append(go)
            proc, conn = _start_worker((settings, lo, hi, autoreset_mode, render, self._shared.shm.name, specs), go)
            self._procs.append(proc)
            self._conns.append(conn)
        try:
            self._all("ping")
        except BaseException:
            self.close()
            raise

    @property
    def num_workers(self) -> int:
        return len(self.bounds)

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    # ------------------------------------------------------------------ the workers

    def _send(self, k: int, command: str, args: tuple = ()) -> None:
        self._check_open()
        try:
            self._conns[k].send((command, args))
        except (OSError, ValueError):
            self._died(k, command)

    def _receive(self, workers: list[int], command: str) -> list[Any]:
        """The replies of ``workers`` in order; a worker that died raises :class:`WorkerError`,
        one that raised re-raises its exception here."""
        replies: dict[int, Any] = {}
        pending = {self._conns[k]: k for k in workers}
        failure = None
        try:
            while pending:
                for ready in wait(list(pending)):  # readable: a reply, or the end of a dead worker's socket
                    k = pending.pop(ready)
                    try:
                        status, *payload = ready.recv()
                    except (EOFError, OSError):
                        self._died(k, command)
                    if status == "error" and failure is None:
                        failure = payload
                    replies[k] = payload[0] if status == "ok" else None
        except BaseException:  # interrupted (KeyboardInterrupt) with replies outstanding
            self._interrupted(command)
            raise
        if failure is not None:
            exc, remote = failure
            raise exc from RuntimeError(f"in a worker process:\n{remote}")
        return [replies[k] for k in workers]

    def _all(self, command: str, args_of=lambda k: ()) -> list[Any]:
        workers = list(range(len(self.bounds)))
        for k in workers:
            self._send(k, command, args_of(k))
        return self._receive(workers, command)

    def _one(self, b: int, command: str, *args) -> Any:
        if not 0 <= b < self.num_envs:
            raise IndexError(f"env {b} of {self.num_envs}")
        k = int(self._owner[b])
        self._send(k, command, (b - self.bounds[k][0], *args))
        return self._receive([k], command)[0]

    def _interrupted(self, command: str) -> None:
        """Close the env after ``command`` was interrupted before every worker answered: the
        workers' worlds may be a step ahead of this process, and their replies would answer the
        next command."""
        if not self._closed:
            self._closed_why = f"{command!r} was interrupted before every worker had answered"
            self.close()

    def _died(self, k: int, command: str):
        proc = self._procs[k]
        try:
            code = proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        lo, hi = self.bounds[k]
        for other in self._procs:  # the env is lost: the others are stopped now, not asked
            if other.poll() is None:
                other.kill()
        self.close()
        raise WorkerError(f"worker {k} (pid {proc.pid}, envs {lo}..{hi - 1}) died during {command!r} "
                          f"(exit code {code}); the vector env is closed")

    # ------------------------------------------------------------------ the Batch interface

    @property
    def started(self) -> bool:
        return bool(self._started.all())

    @property
    def ended(self) -> np.ndarray:
        return self.rules.ended

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return state_bounds(self.settings)

    def reset(self, seed=None, options: dict | None = None) -> np.ndarray:
        mask = reset_mask(options, self.num_envs)
        self.reset_worlds(world_seeds(seed, self.num_envs), mask)
        return mask

    def reset_worlds(self, seeds: list[int | None], mask: np.ndarray) -> None:
        self._all("reset", lambda k: (seeds[slice(*self.bounds[k])], mask[slice(*self.bounds[k])]))
        self._started |= mask
        self.rules.ended[mask] = False
        self.tick += 1

    def observe(self) -> np.ndarray:
        self._check_open()
        return self._arrays["obs"].copy()

    def active(self) -> np.ndarray:
        self._check_open()
        return self.rules.active(self.started)

    def step(self, actions: np.ndarray, active: np.ndarray) -> BatchStep:
        self.step_async(actions, active)
        return self.step_wait()

    def step_async(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Hand the checked actions to the workers and let them step (see :meth:`step_wait`)."""
        self._check_open()
        a = self._arrays
        a["actions"][...] = actions
        a["active"][...] = active
        try:
            for k in range(len(self.bounds)):
                if self._go:
                    os.eventfd_write(self._go[k], 1)
                else:
                    self._send(k, "step")
        except KeyboardInterrupt:  # some workers woken, others not
            self._interrupted("step")
            raise

    def step_wait(self) -> BatchStep:
        a = self._arrays
        replies = self._receive(list(range(len(self.bounds))), "step")
        reports: dict[int, MissionReport] = {}
        finals = []
        for shard_reports, final_obs in replies:
            reports.update(shard_reports)
            if final_obs is not None:
                finals.append(final_obs)
        ended = a["ended"].copy()
        self.rules.after_step(ended)
        self.tick += 1
        return BatchStep(a["obs"].copy(), a["rewards"].copy(), a["team"].copy(), a["costs"].copy(),
                         a["terminated"].copy(), a["truncated"].copy(), a["stepped"].copy(), ended,
                         a["restarted"].copy(), reports, np.concatenate(finals) if finals else None)

    def state(self) -> np.ndarray:
        if not self.started:
            raise RuntimeError("call reset() first")
        return np.concatenate(self._all("state"))

    @property
    def team_return(self) -> np.ndarray:
        return np.concatenate(self._all("team_return"))

    def report(self, b: int) -> MissionReport:
        return self._one(b, "report")

    def mission_start(self, b: int) -> dict[str, Any]:
        return self._one(b, "mission_start")

    def frame(self, b: int) -> np.ndarray:
        return self._one(b, "frame")

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._arrays = {}
            self._finalizer()

    def __reduce__(self):
        raise TypeError("a vector env with worker processes cannot be pickled or copied (its worlds live in "
                        "the workers); make it with num_workers=1 to pickle or copy it")


def make_batch(settings: EnvSettings, num_envs: int, autoreset_mode: str = "NextStep", render: bool = False,
               num_workers: int = 1, label=env_and_drone):
    """The worlds of a vector env: in this process (``num_workers=1``) or sharded over worker
    processes (:class:`~.workers.ShardedBatch`); ``label(world, drone)`` names a drone in the
    action errors."""
    workers = check_count("num_workers", num_workers, 1, MAX_WORKERS)
    if workers == 1:
        return Batch(settings, num_envs, autoreset_mode, render, label)
    return ShardedBatch(settings, num_envs, autoreset_mode, render, workers, label)
