"""An object in a worker process: its calls come back in order as futures, its exceptions typed,
and a worker that is closed or dies fails what is pending with RemoteDied, never a hang."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.tracking.remote import InThread, Remote, RemoteCallFailed, RemoteDied


class Counter:
    """Test helper built in the worker (importable there only through the caller's sys.path)."""

    def __init__(self, start: int) -> None:
        self.total = start

    def add(self, values: np.ndarray) -> int:
        self.total += int(np.sum(values))
        return self.total

    def pid(self) -> int:
        return os.getpid()

    def echo(self, value: int) -> int:
        return value

    def fail(self) -> None:
        raise BadInput("a typed error from the worker")

    def lock(self) -> threading.Lock:
        return threading.Lock()  # cannot be pickled

    def exit(self) -> None:
        os._exit(3)

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


class Broken:
    def __init__(self) -> None:
        raise BadInput("the factory's own error")


@pytest.mark.parametrize("runner", [Remote, InThread])
def test_calls_run_in_order_and_errors_come_back_typed(runner):
    remote = runner(Counter, 10)
    futures = [remote.call("add", np.arange(k)) for k in range(5)]  # 0, 0, 1, 3, 6 added in turn
    assert [f.result(timeout=30) for f in futures] == [10, 10, 11, 14, 20]
    with pytest.raises(BadInput, match="typed error"):
        remote.call("fail").result(timeout=30)
    assert remote.call("add", np.ones(2)).result(timeout=30) == 22  # the worker goes on after an error
    assert remote.alive
    remote.close()
    assert not remote.alive
    with pytest.raises(RemoteDied):
        remote.call("add", np.ones(2))


def test_the_object_lives_in_another_process():
    remote = Remote(Counter, 0)
    assert remote.call("pid").result(timeout=30) != os.getpid()
    remote.close()


def test_what_cannot_cross_is_a_clear_error_and_the_worker_goes_on():
    remote = Remote(Counter, 0)
    with pytest.raises(RemoteCallFailed, match="could not be pickled"):
        remote.call("lock").result(timeout=30)
    with pytest.raises(TypeError):  # an argument that does not pickle: nothing is sent
        remote.call("add", threading.Lock())
    assert remote.call("add", np.ones(3)).result(timeout=30) == 3
    assert remote.alive
    remote.close()


def test_an_error_in_the_worker_carries_its_traceback():
    remote = Remote(Counter, 0)
    with pytest.raises(BadInput) as info:
        remote.call("fail").result(timeout=30)
    assert any("in the worker process" in note and "in fail" in note for note in info.value.__notes__)
    remote.close()


def test_a_worker_that_dies_fails_what_is_pending_and_later_calls():
    remote = Remote(Counter, 0)
    dying, after = remote.call("exit"), remote.call("add", np.ones(1))
    for future in (dying, after):
        with pytest.raises(RemoteDied, match="exit code 3"):
            future.result(timeout=30)
    assert not remote.alive
    with pytest.raises(RemoteDied):
        remote.call("add", np.ones(1))


def test_a_worker_killed_mid_call_fails_it():
    remote = Remote(Counter, 0)
    busy = remote.call("sleep", 30.0)
    time.sleep(0.5)
    remote._process.kill()
    with pytest.raises(RemoteDied):
        busy.result(timeout=30)


@pytest.mark.parametrize("runner", [Remote, InThread])
def test_a_factory_that_fails_fails_every_call_with_its_own_error(runner):
    remote = runner(Broken)
    for _ in range(2):
        with pytest.raises(BadInput, match="the factory's own error"):
            remote.call("add", np.ones(1)).result(timeout=30)
    remote.close()


def test_a_future_cannot_be_cancelled_and_the_answers_stay_in_step():
    remote = Remote(Counter, 0)
    first = remote.call("sleep", 0.2)
    assert not first.cancel()  # the worker answers every call, so none can be dropped
    assert remote.call("add", np.ones(2)).result(timeout=30) == 2
    remote.close()


def test_calls_from_many_threads_get_their_own_answers():
    remote = Remote(Counter, 0)
    wrong = []

    def ask(k: int) -> None:
        for _ in range(50):
            if remote.call("echo", k).result(timeout=30) != k:
                wrong.append(k)

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wrong == []
    remote.close()


def test_close_waits_for_the_calls_made_so_far():
    remote = Remote(Counter, 0)
    last = remote.call("add", np.ones(5))
    remote.close()
    assert last.result(timeout=30) == 5
    assert remote._process.returncode == 0


def test_a_forked_process_lets_go_of_the_worker():
    remote = Remote(Counter, 0)
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its copy cannot reach the worker, and it holds nothing open
        try:
            remote.call("pid")
            os.write(write, b"reached")
        except RemoteDied:
            os.write(write, b"refused")
        time.sleep(60)
        os._exit(0)
    try:
        assert os.read(read, 16) == b"refused"
        remote.close()  # the child still lives, yet the worker sees its input close
        assert remote._process.returncode == 0  # it exited, it was not killed
    finally:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
        os.close(read)
        os.close(write)


def test_ctrl_c_is_left_to_the_caller():
    remote = Remote(Counter, 0)
    remote.call("pid").result(timeout=30)  # built, its signal handling set
    os.kill(remote._process.pid, signal.SIGINT)  # what a Ctrl-C sends to the whole process group
    assert remote.call("add", np.ones(2)).result(timeout=30) == 2
    remote.close()
