"""builder.resolve refuses stages that cannot work together before anything is built or moves."""

import pytest

from shapeservo.builder import Method, recorded, resolve
from shapeservo.errors import BadInput
from shapeservo.registry import TASKS


@pytest.mark.parametrize("method, message", [
    (Method(model="none", controller="gain-servo"), "gain-servo with model none.*has none.*twist-servo"),
    (Method(model="dnn", controller="ppc"), "ppc with model dnn: the controller reads the model's Jacobian"),
    (Method(model="broyden", controller="teach-transfer"), "plans only with teach-library"),
])
def test_a_controller_and_a_model_that_cannot_work_together_are_refused(method, message):
    with pytest.raises(BadInput, match=message):
        resolve("rope-reshape-v0", method, 0)


def test_a_feature_that_cannot_fit_on_the_exploration_is_refused_with_the_count_it_needs():
    fpfh = Method(model="broyden", feature="fpfh-pca", controller="gain-servo")
    with pytest.raises(BadInput, match=r"30 principal components.*at least 31.*gives 21.*explore_samples >= 30"):
        resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=20",))
    with pytest.raises(BadInput, match="gives 1 "):  # no exploration: nothing to fit on
        resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=0", "feature.components=1"))
    assert resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=20", "feature.components=20")).method == fpfh
    assert resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=30",)).configs["feature"].components == 30


def test_a_replay_checks_the_fit_against_the_recorded_exploration():
    run = resolve("rope-reshape-v0", Method(), 0, ("loop.explore_samples=20",)).as_dict()
    with pytest.raises(BadInput, match="explore_samples = 20 gives 21"):
        recorded(run, Method(feature="fpfh-pca"))
    assert recorded(run, Method(feature="fpfh-pca"), ("feature.components=20",)).configs["feature"].components == 20


@pytest.mark.parametrize("task", sorted(TASKS.names()))
def test_every_tasks_own_method_passes_the_checks(task):
    run = resolve(task, Method(), 0)
    assert run.method.model and run.method.controller
