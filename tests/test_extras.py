"""Optional dependencies: a stage or option whose extra is not installed is refused before any
work, with the pip command that brings it (modules made absent by patching ``extras.installed``)."""

from pathlib import Path

import pytest
from click.testing import CliRunner

from shapeservo import extras
from shapeservo.builder import Method, resolve
from shapeservo.cli import cli
from shapeservo.errors import BadInput, ConfigError, MissingExtra
from shapeservo.registry import MODELS, Registry


@pytest.fixture
def absent(monkeypatch):
    """``absent(name, ...)``: those modules cannot be found from now on in this test."""
    def make(*names: str) -> None:
        real = extras.installed
        monkeypatch.setattr(extras, "installed", lambda m: m not in names and real(m))
    return make


def test_require_names_what_needs_the_modules_and_the_extra(absent):
    absent("torch", "rosbags")
    extras.require("nothing", "sklearn")  # installed: no error
    with pytest.raises(MissingExtra) as caught:
        extras.require("a stage", "torch", "sklearn", "rosbags")
    assert str(caught.value) == ("a stage needs torch, rosbags, which is not installed: "
                                 "pip install 'shapeservo[hardware,learn]'")
    assert isinstance(caught.value, ConfigError) and isinstance(caught.value, ImportError)
    assert extras.install_hint(("torch", "sklearn")) == "needs shapeservo[learn]" and extras.install_hint(()) == ""


def test_a_stage_names_the_extra_it_needs_and_listing_it_imports_nothing(absent, monkeypatch):
    registry: Registry[object] = Registry("model")
    registry.register("fake", "shapeservo_no_such_module:Fake", "a model", requires=("torch",))
    assert registry.summary("fake") == "a model; needs shapeservo[learn]"  # its module is never imported
    assert MODELS.summary("dnn").endswith("needs shapeservo[learn]")
    absent("torch")
    with pytest.raises(MissingExtra, match=r"model 'fake' needs torch.*shapeservo\[learn\]"):
        registry.require("fake")
    assert not registry.available("fake") and not MODELS.available("dnn") and MODELS.available("lm")
    # a module that imports an extra at its top: MissingExtra from the factory, not ModuleNotFoundError
    monkeypatch.setitem(extras.EXTRA_OF, "shapeservo_no_such_module", "learn")
    registry.register("top", "shapeservo_no_such_module:Fake", "imports it")
    with pytest.raises(MissingExtra, match="model 'top' needs shapeservo_no_such_module"):
        registry.factory("top")


def test_resolve_asks_only_the_stages_its_caller_runs(absent):
    absent("sklearn", "torch")  # fpfh-pca's PCA and fuzzy's K-means: a run would fail only after its exploration
    with pytest.raises(MissingExtra, match="feature 'fpfh-pca' needs sklearn"):
        resolve("sheet-bend-v0", Method(model="lm"), 0, ())
    with pytest.raises(MissingExtra, match="model 'fuzzy' needs sklearn"):
        resolve("rope-docking-v0", Method(), 0, ())
    resolve("rope-docking-v0", Method(), 0, (), runs_model=False)  # the env: its model is never built
    resolve("lab-v0", Method(), 0, (), explores=False)  # goal capture, the recorders: the task alone
    # the hints of another refusal list only the models that can be built here; its own error stands
    with pytest.raises(BadInput, match=r"reads the model's Jacobian.*\(models with one: broyden, linear\)"):
        resolve("rope-reshape-v0", Method(model="lm", controller="ppc"), 0, ())


@pytest.mark.parametrize(("args", "module", "what"), [
    (["run", "rope-reshape-v0", "--record", "REC"], "rosbags", "run --record"),
    (["run", "rope-reshape-v0", "--rerun"], "rerun", "run --rerun"),
    (["replay", "REC"], "rosbags", "replay"),
])
def test_cli_options_refuse_a_missing_extra_before_any_work(absent, tmp_path: Path, args, module, what):
    (tmp_path / "REC").mkdir()
    absent(module)
    args = [str(tmp_path / a) if a == "REC" else a for a in args]
    result = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, MissingExtra) and str(result.exception).startswith(f"{what} needs {module}")
    assert not (tmp_path / "out").exists()  # nothing built, nothing written
