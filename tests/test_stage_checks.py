"""builder.resolve refuses stages that cannot work together before anything is built or moves."""

import pytest

from shapeservo.builder import Method, recorded, resolve
from shapeservo.errors import BadInput
from shapeservo.registry import TASKS


@pytest.mark.parametrize("method, message", [
    (Method(model="none", controller="gain-servo"), "gain-servo with model none.*does not give.*twist-servo"),
    (Method(model="teach-library", controller="gain-servo"), "teach-library does not give.*teach-transfer"),
    (Method(model="dnn", controller="ppc"), "ppc with model dnn: the controller reads the model's Jacobian.*broyden"),
    (Method(model="broyden", controller="teach-transfer"), "plans only with teach-library"),
])
def test_a_controller_and_a_model_that_cannot_work_together_are_refused(method, message):
    with pytest.raises(BadInput, match=message):
        resolve("rope-reshape-v0", method, 0)


def test_a_feature_that_cannot_fit_on_the_exploration_is_refused_with_the_count_it_needs():
    fpfh = Method(model="broyden", feature="fpfh-pca", controller="gain-servo")
    with pytest.raises(BadInput, match=r"30 principal components on at least 31 percepts.*gives 21: set "
                                       r"loop.explore_samples >= 30, or lower feature.components"):
        resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=20",))
    fitless = Method(model="none", feature="fpfh-pca", controller="twist-servo")
    with pytest.raises(BadInput, match="fits nothing.* gives 0"):  # no exploration: nothing to fit on
        resolve("rope-reshape-v0", fitless, 0, ("loop.explore_samples=0", "feature.components=1"))
    assert resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=20",), explores=False).method == fpfh
    assert resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=20", "feature.components=20")).method == fpfh
    assert resolve("rope-reshape-v0", fpfh, 0, ("loop.explore_samples=30",)).configs["feature"].components == 30


@pytest.mark.parametrize("model", ["broyden", "dnn", "gp", "lm"])
def test_a_model_fitted_on_the_exploration_is_refused_without_one(model):
    method = Method(model=model, controller="gain-servo")
    with pytest.raises(BadInput, match=f"model {model} is fitted on the exploration's samples and "
                                       r"loop.explore_samples = 0 explores nothing: set loop.explore_samples >= 2, "
                                       r"or choose a model that needs no fit where the task allows it "
                                       r"\(none, teach-library\)"):
        resolve("rope-reshape-v0", method, 0, ("loop.explore_samples=0",))
    assert resolve("rope-reshape-v0", method, 0, ("loop.explore_samples=0",), explores=False).method.model == model
    # a caller that runs no model (the Gymnasium env) may explore nothing
    assert resolve("rope-reshape-v0", method, 0, ("loop.explore_samples=0",), runs_model=False).method.model == model
    saved = resolve("rope-reshape-v0", Method(), 0, ("loop.explore_samples=0",), explores=False).as_dict()
    with pytest.raises(BadInput, match="the recorded run explored nothing: replay a run that explored"):
        recorded(saved, method)
    fitless = Method(model="none", controller="twist-servo")
    assert resolve("rope-reshape-v0", fitless, 0, ("loop.explore_samples=0",)).method.model == "none"


def test_a_replay_checks_the_fit_against_the_recorded_exploration():
    run = resolve("rope-reshape-v0", Method(), 0, ("loop.explore_samples=20",)).as_dict()
    with pytest.raises(BadInput, match=r"recorded exploration \(20 samples and the start\) gives 21: replay a "
                                       "run that explored more, or lower feature.components"):
        recorded(run, Method(feature="fpfh-pca"))
    assert recorded(run, Method(feature="fpfh-pca"), ("feature.components=20",)).configs["feature"].components == 20


@pytest.mark.parametrize("task", sorted(TASKS.names()))
def test_every_tasks_own_method_passes_the_checks(task):
    run = resolve(task, Method(), 0)
    assert run.method.model and run.method.controller


def test_dataset_collect_is_checked_against_the_frames_it_fits_on_not_the_loops_exploration(tmp_path):
    from shapeservo.offline.dataset import collect

    with pytest.raises(BadInput, match="collect's first min.*gives 20: record 31 frames or more"):
        collect("sheet-bend-v0", 20, tmp_path / "d.h5", overrides=("loop.explore_samples=20",), progress=False)
    assert not (tmp_path / "d.h5").exists()


def test_dataset_collect_refuses_an_unordered_feature_whose_differences_mean_nothing(tmp_path):
    from shapeservo.offline.dataset import collect

    with pytest.raises(BadInput, match="feature cloud is an unordered point set"):
        collect("rope-reshape-v0", 20, tmp_path / "d.h5", progress=False, feature="cloud")
    assert not (tmp_path / "d.h5").exists()
