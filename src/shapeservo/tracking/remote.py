"""An object kept in a worker process of its own, its methods called from this one as futures.

``Remote(factory, *args)`` starts ``python -m shapeservo.tracking.remote`` (a subprocess, not
multiprocessing: it starts the same from a script, a notebook, stdin or a daemonic pool worker, and
imports nothing of the caller's ``__main__``), builds ``factory(*args)`` there and answers
``call(name, *args)`` with a :class:`concurrent.futures.Future` of ``obj.name(*args)``. Calls run in
the order they were made, one at a time; arguments, results and exceptions cross as pickles over
two pipes (``factory`` too: by reference, a module-level class or function the worker can import,
with this process's ``sys.path``). A thread of this process waits for the answers, blocked in a
read that holds no lock, so the worker's computing contends with nothing here: the reason to use
it over a thread, whose pure-Python and NumPy-indexing steps hold Python's global interpreter lock
against this process's own (graph-tsdf's fusion on a thread slowed its tracking by a third).

The worker runs its BLAS on one thread (it is meant to take one core) and ends when ``close()`` is
called, when this object is collected, or when this process exits or dies (its pipe closes).
A worker that dies mid-call fails every pending future with :class:`RemoteDied`.
"""

from __future__ import annotations

import collections
import os
import pickle
import struct
import subprocess
import sys
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, BinaryIO

from shapeservo.errors import ShapeServoError

# the worker's BLAS and OpenMP pools: one thread
_ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


class RemoteDied(ShapeServoError, RuntimeError):
    """The worker process ended before it answered a call."""


_LENGTH = struct.Struct("<Q")  # each message: its pickle's length, then the pickle


def _send(pipe: BinaryIO, message: object) -> None:
    _write(pipe, pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _write(pipe: BinaryIO, data: bytes) -> None:
    pipe.write(_LENGTH.pack(len(data)) + data)
    pipe.flush()


def _receive(pipe: BinaryIO) -> bytes:
    """The next message's pickle; EOFError at the pipe's end."""
    head = pipe.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        raise EOFError
    (size,) = _LENGTH.unpack(head)
    data = pipe.read(size)
    if len(data) < size:
        raise EOFError
    return data


def _answer(pipe: BinaryIO, pending: collections.deque[Future[Any]], process: subprocess.Popen[bytes]) -> None:
    """The reader thread: each answer resolves the oldest pending future; at the pipe's end the rest fail."""
    try:
        with pipe:
            while True:
                data = _receive(pipe)
                future = pending.popleft()
                try:
                    ok, value = pickle.loads(data)
                except Exception as exc:  # noqa: BLE001 - e.g. an exception class that does not unpickle
                    ok, value = False, RemoteDied(f"the worker's answer could not be read: {exc!r}")
                if ok:
                    future.set_result(value)
                else:
                    future.set_exception(value)
    except (EOFError, OSError):
        pass
    code = process.wait()
    while pending:
        pending.popleft().set_exception(RemoteDied(f"the worker process ended (exit code {code}) before it answered"))


def _stop(pipe: BinaryIO, process: subprocess.Popen[bytes]) -> None:
    """Close the worker's input (it then exits) and wait for it, killing it after 10 s."""
    try:
        pipe.close()
    except OSError:
        pass
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


class Remote:
    """``factory(*args)`` built in a worker process; ``call(name, *args)`` -> Future of its method's
    result (or the exception it raised, re-raised here by ``Future.result``)."""

    def __init__(self, factory: Callable[..., Any], *args: Any) -> None:
        worker_in, to_worker = os.pipe()  # (read end, write end)
        from_worker, worker_out = os.pipe()
        env = {**os.environ, **_ONE_THREAD}
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__, str(worker_in), str(worker_out)],
                pass_fds=(worker_in, worker_out), env=env, stdin=subprocess.DEVNULL)
        finally:
            os.close(worker_in)
            os.close(worker_out)
        self._pipe = os.fdopen(to_worker, "wb")
        self._pending: collections.deque[Future[Any]] = collections.deque()
        reader = os.fdopen(from_worker, "rb")
        threading.Thread(target=_answer, args=(reader, self._pending, self._process), daemon=True,
                         name="shapeservo remote reader").start()
        self._stop = weakref.finalize(self, _stop, self._pipe, self._process)
        _send(self._pipe, list(sys.path))
        self.call("__init__", factory, args)  # its failure comes out of the first result asked for

    def call(self, name: str, *args: Any) -> Future[Any]:
        """Future of ``obj.name(*args)``, run after every earlier call; RemoteDied once the worker has ended."""
        if not self.alive:
            raise RemoteDied(f"the worker process has ended (exit code {self._process.poll()})")
        data = pickle.dumps((name, args), protocol=pickle.HIGHEST_PROTOCOL)  # before anything is sent
        future: Future[Any] = Future()
        self._pending.append(future)
        try:
            _write(self._pipe, data)
        except (OSError, ValueError) as exc:  # the pipe closed under us: the worker is gone
            self._pending.remove(future)
            raise RemoteDied(f"the worker process has ended ({exc})") from exc
        return future

    @property
    def alive(self) -> bool:
        """Whether the worker still answers: not closed, not ended."""
        return self._stop.alive and self._process.poll() is None

    def close(self) -> None:
        """End the worker (after the calls made so far); later calls raise RemoteDied."""
        self._stop()


class InThread:
    """Remote's interface on one thread of this process: ``factory(*args)`` built there, its calls run in order."""

    def __init__(self, factory: Callable[..., Any], *args: Any) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shapeservo in-thread")
        self._obj = self._pool.submit(factory, *args)
        self._open = True

    def call(self, name: str, *args: Any) -> Future[Any]:
        """Future of ``obj.name(*args)``, run after every earlier call; RemoteDied once closed."""
        if not self._open:
            raise RemoteDied("the worker thread was closed")
        return self._pool.submit(lambda: getattr(self._obj.result(), name)(*args))

    @property
    def alive(self) -> bool:
        """Whether it still answers: not closed."""
        return self._open

    def close(self) -> None:
        """End the thread after the calls made so far."""
        self._open = False
        self._pool.shutdown(wait=False)


def _serve(source: BinaryIO, sink: BinaryIO) -> None:
    """The worker: build the object, then answer calls until the input closes."""
    try:
        sys.path[:] = pickle.loads(_receive(source))
    except EOFError:
        return
    obj: Any = None
    while True:
        try:
            data = _receive(source)
        except EOFError:
            return
        name = "?"
        try:
            name, args = pickle.loads(data)
            if name == "__init__":
                factory, factory_args = args
                obj, value = factory(*factory_args), None
            else:
                value = getattr(obj, name)(*args)
            answer: tuple[bool, Any] = (True, value)
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
            answer = (False, exc)
        try:
            _send(sink, answer)
        except Exception as exc:  # noqa: BLE001 - a result or exception that does not pickle
            _send(sink, (False, RemoteDied(f"the worker's answer to {name} could not be pickled: {exc!r}")))


if __name__ == "__main__":
    # the module under its own name, so that what the worker pickles (RemoteDied) unpickles in the caller
    from shapeservo.tracking import remote

    with os.fdopen(int(sys.argv[1]), "rb") as source, os.fdopen(int(sys.argv[2]), "wb") as sink:
        remote._serve(source, sink)
