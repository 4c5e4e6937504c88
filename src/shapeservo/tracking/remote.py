"""An object kept in a worker process of its own, its methods called from this one as futures.

``Remote(factory, *args)`` starts ``python -m shapeservo.tracking.remote`` (a subprocess, not
multiprocessing: it starts the same from a script, a notebook, stdin or a daemonic pool worker, and
imports nothing of the caller's ``__main__``) with this process's ``sys.path``, builds
``factory(*args)`` there and answers ``call(name, *args)`` with a
:class:`concurrent.futures.Future` of ``obj.name(*args)``. Calls run in the order they were made
(from any thread), one at a time; arguments, results and exceptions cross as pickles over two pipes
(``factory`` too: by reference, a module-level class or function the worker can import). An
exception raised there is raised here by ``Future.result`` with the worker's traceback as a note;
one that cannot cross comes as RemoteCallFailed. A thread of this process waits for the answers,
blocked in a read that holds no lock, so the worker's computing contends with nothing here: the
reason to use it over a thread, whose pure-Python and NumPy-indexing steps hold Python's global
interpreter lock against this process's own (docs/methods.md, graph-tsdf's fusion).

The worker runs its BLAS on one thread (it is meant to take one core), in a process group of its
own and ignoring SIGINT (a Ctrl-C is the caller's to handle), and ends when ``close()`` is called,
when this object is collected, or when this
process exits or dies (its pipe closes; a process forked from this one closes its copy at once and
cannot use the object). A worker that dies mid-call fails every pending future with RemoteDied.
"""

from __future__ import annotations

import collections
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import traceback
import weakref
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, BinaryIO

from shapeservo.errors import ShapeServoError

# the worker's BLAS and OpenMP pools: one thread
_ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
_LENGTH = struct.Struct("<Q")  # each message: its pickle's length, then the pickle
_CLOSE_WAIT_S = 10.0  # how long close() waits for the worker to finish its calls before killing it


class RemoteDied(ShapeServoError, RuntimeError):
    """The worker process ended before it answered a call (or this process cannot reach it)."""


class RemoteCallFailed(ShapeServoError, RuntimeError):
    """A call's answer could not cross between the processes (it does not pickle or unpickle)."""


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
    """The reader thread: each answer resolves the oldest pending future; once no more can come
    (the pipe's end, or anything going wrong here) the worker is ended and the rest fail."""
    try:
        with pipe:
            while True:
                data = _receive(pipe)
                future = pending[0]  # left queued until resolved, so that a failure here fails it too
                try:
                    ok, value = pickle.loads(data)
                except Exception as exc:  # noqa: BLE001 - e.g. an exception class that does not unpickle
                    ok, value = False, RemoteCallFailed(f"the worker's answer could not be read here: {exc!r}")
                if ok:
                    future.set_result(value)
                else:
                    future.set_exception(value)
                pending.popleft()
    except (EOFError, OSError):  # the worker has ended or is ending
        pass
    except BaseException:  # noqa: BLE001 - a MemoryError, an unpickling SystemExit: no answer can follow
        process.kill()
    code = process.wait()
    while pending:
        pending.popleft().set_exception(RemoteDied(f"the worker process ended (exit code {code}) before it answered"))


def _stop(pipe: BinaryIO, process: subprocess.Popen[bytes]) -> None:
    """Close the worker's input (it exits once its calls are done) and wait for it; kill it after _CLOSE_WAIT_S."""
    try:
        pipe.close()
    except OSError:
        pass
    try:
        process.wait(timeout=_CLOSE_WAIT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


_LIVE: weakref.WeakSet[Remote] = weakref.WeakSet()  # this process's remotes, for a fork to let go of


def _after_fork() -> None:
    """In a forked child: let go of every remote's pipes (their descriptors pointed at /dev/null, as
    one atomic step that takes no lock a thread of the parent may have held) and make it unusable."""
    null = os.open(os.devnull, os.O_RDWR)
    try:
        for live in list(_LIVE):
            live._stop.detach()
            live._lock = threading.Lock()
            for fd in live._fds:
                os.dup2(null, fd)
    finally:
        os.close(null)


os.register_at_fork(after_in_child=_after_fork)


class Remote:
    """``factory(*args)`` built in a worker process; ``call(name, *args)`` -> Future of its method's
    result (or the exception it raised, re-raised here by ``Future.result``; a factory's exception
    comes out of every call)."""

    def __init__(self, factory: Callable[..., Any], *args: Any) -> None:
        worker_in, to_worker = os.pipe()  # (read end, write end)
        from_worker, worker_out = os.pipe()
        env = {**os.environ, **_ONE_THREAD, "PYTHONPATH": os.pathsep.join(sys.path)}
        try:
            # its own process group: a Ctrl-C at the terminal reaches this process, not the worker
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__, str(worker_in), str(worker_out)],
                pass_fds=(worker_in, worker_out), env=env, stdin=subprocess.DEVNULL, process_group=0)
        except BaseException:
            os.close(to_worker)
            os.close(from_worker)
            raise
        finally:
            os.close(worker_in)
            os.close(worker_out)
        self._fds = (to_worker, from_worker)
        self._pipe = os.fdopen(to_worker, "wb")
        self._lock = threading.Lock()  # a call queues its future and sends its message as one step
        self._pending: collections.deque[Future[Any]] = collections.deque()
        reader = os.fdopen(from_worker, "rb")
        threading.Thread(target=_answer, args=(reader, self._pending, self._process), daemon=True,
                         name="shapeservo remote reader").start()
        self._stop = weakref.finalize(self, _stop, self._pipe, self._process)
        _LIVE.add(self)
        self.call("__init__", factory, args)

    def call(self, name: str, *args: Any) -> Future[Any]:
        """Future of ``obj.name(*args)``, run after every earlier call; RemoteDied once the worker
        has ended. An argument that does not pickle raises here, and nothing is sent."""
        data = pickle.dumps((name, args), protocol=pickle.HIGHEST_PROTOCOL)
        future: Future[Any] = Future()
        future.set_running_or_notify_cancel()  # it cannot be cancelled: the worker answers every call
        with self._lock:
            if not self.alive:
                raise RemoteDied(f"the worker process has ended (exit code {self._process.poll()}) or was closed")
            self._pending.append(future)
            try:
                _write(self._pipe, data)
            except BaseException as exc:
                # a message cut short (a closed pipe, an interrupt) leaves the stream out of step:
                # the worker is ended, and the reader fails this call and any before it
                self._process.kill()
                if isinstance(exc, (OSError, ValueError)):
                    raise RemoteDied(f"the worker process has ended ({exc!r})") from exc
                raise
        return future

    @property
    def alive(self) -> bool:
        """Whether the worker still answers: not closed, not ended."""
        return self._stop.alive and self._process.poll() is None

    def close(self) -> None:
        """End the worker once it has answered the calls made so far (killed if that takes over 10 s)."""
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
        """End the thread once it has run the calls made so far."""
        self._open = False
        self._pool.shutdown(wait=True)


def _serve(source: BinaryIO, sink: BinaryIO) -> None:
    """The worker: build the object, then answer calls until the input closes."""
    obj: Any = None
    failed: Exception | None = None  # the factory's exception, raised again by every call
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
            elif failed is not None:
                raise failed
            else:
                value = getattr(obj, name)(*args)
            answer: tuple[bool, Any] = (True, value)
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
            if name == "__init__":
                failed = exc
            if not any("in the worker process" in note for note in getattr(exc, "__notes__", ())):
                try:
                    exc.add_note("in the worker process:\n" + traceback.format_exc())
                except Exception:  # noqa: BLE001, S110 - an exception that takes no notes goes back without
                    pass
            answer = (False, exc)
        try:
            try:
                data = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as exc:  # noqa: BLE001 - a result or exception that does not pickle
                data = pickle.dumps((False, RemoteCallFailed(f"the worker's answer to {name} could not be "
                                                             f"pickled: {exc!r}")))
            _write(sink, data)
        except OSError:  # the caller has gone
            return


if __name__ == "__main__":
    # the module under its own name, so that what the worker pickles (RemoteDied) unpickles in the caller
    from shapeservo.tracking import remote

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with os.fdopen(int(sys.argv[1]), "rb") as source, os.fdopen(int(sys.argv[2]), "wb") as sink:
        remote._serve(source, sink)
