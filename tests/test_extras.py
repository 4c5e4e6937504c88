"""Optional dependencies: a stage or option whose extra is not installed is refused before any
work, with the pip command that brings it (modules made absent by patching ``find_spec``)."""

from pathlib import Path

import pytest
from click.testing import CliRunner

from shapeservo import extras
from shapeservo.builder import Method, resolve
from shapeservo.cli import cli
from shapeservo.errors import ConfigError, MissingExtra
from shapeservo.registry import MODELS, Registry


@pytest.fixture
def absent(monkeypatch):
    """``absent(name, ...)``: those modules cannot be found from now on in this test."""
    def make(*names: str) -> None:
        real = extras.find_spec
        monkeypatch.setattr(extras, "find_spec", lambda m: None if m in names else real(m))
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


def test_a_registered_stage_is_refused_before_its_module_is_imported(absent):
    registry: Registry[object] = Registry("model")
    registry.register("fake", "shapeservo_no_such_module:Fake", "a model", requires=("torch",))
    assert registry.summary("fake") == "a model; needs shapeservo[learn]"
    absent("torch")
    with pytest.raises(MissingExtra, match=r"model 'fake' needs torch.*shapeservo\[learn\]"):
        registry.factory("fake")  # not a ModuleNotFoundError of the module behind it
    assert registry.summary("fake") == "a model; needs shapeservo[learn]"  # listing imports nothing
    assert MODELS.summary("dnn").endswith("needs shapeservo[learn]")


def test_a_tasks_default_method_without_its_extra_is_refused_at_resolve(absent):
    absent("sklearn")  # fpfh-pca's PCA: a run would fail only after its exploration
    with pytest.raises(MissingExtra, match="feature 'fpfh-pca' needs sklearn"):
        resolve("sheet-bend-v0", Method(model="lm"), 0, ())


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
