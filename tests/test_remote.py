"""An object in a worker process: its calls come back in order as futures, its exceptions typed,
and a worker that is closed or dies fails what is pending with RemoteDied, never a hang."""

import os
import threading

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.tracking.remote import InThread, Remote, RemoteDied


class Counter:
    """Test helper built in the worker (importable there only through the caller's sys.path)."""

    def __init__(self, start: int) -> None:
        self.total = start

    def add(self, values: np.ndarray) -> int:
        self.total += int(np.sum(values))
        return self.total

    def pid(self) -> int:
        return os.getpid()

    def fail(self) -> None:
        raise BadInput("a typed error from the worker")

    def lock(self) -> threading.Lock:
        return threading.Lock()  # cannot be pickled

    def exit(self) -> None:
        os._exit(3)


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
    with pytest.raises(RemoteDied, match="could not be pickled"):
        remote.call("lock").result(timeout=30)
    with pytest.raises(TypeError):  # an argument that does not pickle: nothing is sent
        remote.call("add", threading.Lock())
    assert remote.call("add", np.ones(3)).result(timeout=30) == 3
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


def test_a_factory_that_fails_fails_the_first_call():
    remote = Remote(Counter, "not a number")
    with pytest.raises(TypeError):
        remote.call("add", np.ones(1)).result(timeout=30)  # the object was never built
    remote.close()
