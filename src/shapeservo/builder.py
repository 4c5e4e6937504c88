"""Runs and stages from names: the one builder that the runner, the Gymnasium envs and the CLI
share (docs/architecture.md: it sits below all of them, so no adapter imports the sweep).

``resolve`` turns a task name, a Method (stage names; the task's paper method by default), a seed
and ``key=value`` overrides into a ResolvedRun holding every config; ``build(run, part)`` makes
the task or a stage from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from shapeservo.config import from_dict, from_saved, parse_overrides, to_dict
from shapeservo.errors import BadInput, ConfigError
from shapeservo.faults import FaultConfig
from shapeservo.loop import LoopConfig
from shapeservo.metrics import MetricsConfig
from shapeservo.registry import CONTROLLERS, FEATURES, MODELS, PERCEPTIONS, TASKS, TRACKERS, Registry
from shapeservo.sim.steps import whole_steps

# --set keys starting with one of these go to that stage's config; every other key to the task's
SECTIONS = ("perception", "tracker", "feature", "model", "controller", "loop", "metrics", "faults")
NO_TRACKER = "none"  # the tracker name that asks for none (--tracker none; in a bench list: the methods without one)


def tracker_name(name: str | None) -> str | None:
    """A tracker's name as given (None or NO_TRACKER: no tracker) -> the Method's (None for none)."""
    return None if name in (None, NO_TRACKER) else name


@dataclass(frozen=True)
class Method:
    """Stage names; a None model, feature or controller takes the task's paper method (its
    ``default_method``); tracker None runs without one (the perceived cloud goes to the feature)."""

    model: str | None = None
    feature: str | None = None
    controller: str | None = None
    perception: str = "depth"
    tracker: str | None = None

    @property
    def name(self) -> str:
        """model+feature+controller, with +track-<tracker> when there is a tracker (results folders)."""
        base = f"{self.model}+{self.feature}+{self.controller}"
        return base if self.tracker is None else f"{base}+track-{self.tracker}"

    def for_task(self, task: str) -> Method:
        """This method with every unnamed stage taken from the task's default method."""
        default = TASKS.factory(task).default_method
        return dataclasses.replace(self, **{k: getattr(self, k) or default[k] for k in ("model", "feature",
                                                                                        "controller")})


@dataclass(frozen=True)
class ResolvedRun:
    """Every config of one run, after defaults, the seed and the overrides."""

    task: str
    method: Method
    seed: int
    configs: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            **dataclasses.asdict(self.method),
            "seed": self.seed,
            "config": {k: to_dict(v) for k, v in self.configs.items()},
        }


def resolve(task: str, method: Method, seed: int, overrides: list[str] | tuple[str, ...] = (),
            explores: bool = True, runs_model: bool = True) -> ResolvedRun:
    """Defaults of every stage, seeds set from ``seed``, then, with a tracker, ``goal.keep_path``
    on where the task has it (the tracker follows the goal's path as the episode's), the task's
    ``default_overrides`` (the settings its paper's method ran with) and its ``stage_overrides`` of
    the stages the method names (a stage's settings on this task: 001 V-D's funnels for ppc), then
    the ``key=value`` overrides; :func:`check_stages` last (``explores``: whether the caller fits
    a learned feature on the loop's exploration, as an episode does; ``runs_model``: whether it
    fits and runs the method's model, as an episode does and the Gymnasium env does not). The
    stages the caller will run are asked for their optional extras first (MissingExtra, before any
    work): the feature where it ``explores``, the model and controller too where it also
    ``runs_model``; :func:`build` asks any other part it builds."""
    method = method.for_task(task)
    parts = _parts(task, method)
    running = (("feature",) if explores else ()) + (("model", "controller") if explores and runs_model else ())
    for part in running:
        registry, name = parts[part]
        registry.require(name)
    classes = {part: registry.factory(name).config_class for part, (registry, name) in parts.items()}
    configs: dict[str, Any] = {k: cls() for k, cls in classes.items()}
    configs["perception"] = dataclasses.replace(configs["perception"], seed=seed)
    configs["loop"] = LoopConfig(seed=seed)
    configs["metrics"] = MetricsConfig()
    configs["faults"] = FaultConfig(seed=seed)
    task_class = TASKS.factory(task)
    named = _stage_settings(task, (method.model, method.feature, method.controller, method.tracker))
    follow = ("goal.keep_path=true",) if method.tracker is not None and _keeps_path(configs["task"]) else ()
    _override(configs, (*follow, *getattr(task_class, "default_overrides", ()), *named, *overrides))
    check_stages(method, configs, explores, runs_model)
    return ResolvedRun(task, method, seed, configs)


def check_stages(method: Method, configs: dict[str, Any], explores: bool = True, runs_model: bool = True) -> None:
    """BadInput for stages that cannot work together, before anything is built or moves: a
    controller that plans only with some models (``plans_with``), commands through the model's
    ``command`` (``uses_command``, True unless it says otherwise) where the model has none
    (``commands = False``: "none", "teach-library"), or reads a Jacobian (``needs_jacobian``) the
    model's class has not; and (``explores``: the run fits on the loop's exploration) a model
    that must be fitted on an exploration (``fits_exploration``, True unless it says otherwise) where
    there is none (:func:`check_model_fit`; only where the caller ``runs_model``), or a feature that
    fits on more percepts than the exploration gives (:func:`check_fit`). A run would otherwise
    explore, then command nothing until its time is up."""
    model, controller = MODELS.factory(method.model), CONTROLLERS.factory(method.controller)
    pair = f"controller {method.controller} with model {method.model}"
    plans_with = getattr(controller, "plans_with", None)
    if plans_with is not None and method.model not in plans_with:
        raise BadInput(f"{pair}: it plans only with {', '.join(plans_with)}")
    if getattr(controller, "uses_command", True) and not getattr(model, "commands", True):
        raise BadInput(f"{pair}: the controller commands through the model's velocity command, which "
                       f"{method.model} does not give (model none runs with twist-servo, teach-library with "
                       "teach-transfer)")
    if getattr(controller, "needs_jacobian", False) and not callable(getattr(model, "jacobian", None)):
        jacobians = [name for name in MODELS.names()
                     if MODELS.available(name) and callable(getattr(MODELS.factory(name), "jacobian", None))]
        raise BadInput(f"{pair}: the controller reads the model's Jacobian, which {method.model} does not give "
                       f"(models with one: {', '.join(jacobians)})")
    timestep = getattr(configs["task"], "timestep", None)
    if timestep is not None:  # a tick of no whole number of physics steps fails at the first motion
        whole_steps(1.0 / configs["loop"].rate_hz, timestep)
    if explores:
        samples = configs["loop"].explore_samples
        if runs_model:
            check_model_fit(method.model, samples, "loop.explore_samples = 0 explores nothing",
                            "set loop.explore_samples >= 2")
        check_fit(method.feature, configs["feature"], exploration_percepts(samples),
                  f"the exploration (loop.explore_samples = {samples}: the start and one per sample; 0 fits "
                  "nothing)", lambda count: f"set loop.explore_samples >= {count - 1}")


def exploration_percepts(samples: int) -> int:
    """The percepts the loop's exploration of ``samples`` gives to fit on: the start and one per
    sample, none at all without samples (the loop then fits nothing)."""
    return samples + 1 if samples else 0


def check_model_fit(model: str, samples: int, source: str, more: str) -> None:
    """BadInput when ``model`` must be fitted on an exploration (``fits_exploration``, True unless
    its class says otherwise: "none" and "teach-library" need none) and the exploration has no
    ``samples``: every tick would be a zero command (NotFitted) until the time is up. ``source``
    says why there are none, ``more`` how to get some."""
    if samples or not getattr(MODELS.factory(model), "fits_exploration", True):
        return
    fitless = [name for name in MODELS.names()
               if MODELS.available(name) and not getattr(MODELS.factory(name), "fits_exploration", True)]
    raise BadInput(f"model {model} is fitted on the exploration's samples and {source}: {more}, or choose a "
                   f"model that needs no fit where the task allows it ({', '.join(fitless)})")


def check_fit(feature: str, feature_config: Any, percepts: int, source: str, more: Callable[[int], str]) -> None:
    """BadInput when the feature fits on more percepts than ``percepts`` (its ``fit_needs(cfg)``:
    the fewest, what for, the setting that asks for less); ``source`` says where the percepts
    come from, ``more(count)`` how to get ``count`` of them."""
    fit_needs = getattr(FEATURES.factory(feature), "fit_needs", None)
    if fit_needs is None:
        return
    count, purpose, setting = fit_needs(feature_config)
    if percepts < count:
        raise BadInput(f"feature {feature} fits {purpose} on at least {count} percepts and {source} gives "
                       f"{percepts}: {more(count)}, or lower {setting}")


def _keeps_path(task_config: Any) -> bool:
    """Whether a task's config can keep its goal's path (``goal.keep_path``)."""
    goal = getattr(task_config, "goal", None)
    return dataclasses.is_dataclass(goal) and any(f.name == "keep_path" for f in dataclasses.fields(goal))


def _stage_settings(task: str, stages: Sequence[str | None]) -> list[str]:
    """The task's ``stage_overrides`` (``key=value``) of the named ``stages``, in their order."""
    staged = getattr(TASKS.factory(task), "stage_overrides", {})
    return [o for name in stages if name for o in staged.get(name, ())]


def _override(configs: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> None:
    """Apply ``key=value`` overrides to ``configs`` (part -> config) in place; a key outside
    SECTIONS goes to the task's config."""
    for key, value in parse_overrides(overrides).items():
        section = key if key in SECTIONS else "task"
        if section not in configs:
            raise ConfigError(f"override {key}=...: this run has no {key} stage (name one, as in --{key} <name>)")
        data = value if section == key else {key: value}
        if section == key and not isinstance(value, dict):
            raise ConfigError(f"override {key}={value!r}: name a field, as in {key}.<field>=...")
        configs[section] = from_dict(type(configs[section]), data, base=configs[section], path=section)


def recorded(run: dict[str, Any], method: Method, overrides: list[str] | tuple[str, ...] = ()) -> ResolvedRun:
    """The ResolvedRun of a recorded run's dict (``ResolvedRun.as_dict()``) with the stages of
    ``method`` (None: the recorded one): a stage named as recorded keeps its recorded config
    (every field of it: ConfigError names one the recording lacks, no default stands in), a
    stage named anew starts from its defaults and the task's ``stage_overrides`` of it, as
    ``resolve`` gives it (tracker "none": without one); then the ``key=value`` overrides of the
    stages a replay runs (perception, tracker, feature, model). The task is not rebuilt (a replay
    needs none)."""
    try:
        names = {part: run[part] for part in ("model", "feature", "controller", "perception", "tracker")}
        seed, task, saved = int(run["seed"]), str(run["task"]), dict(run["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"a recorded run needs task, seed, config and every stage's name: {exc}") from exc
    chosen = Method(**{part: getattr(method, part) or names[part] for part in names})
    if chosen.tracker == "none":
        chosen = dataclasses.replace(chosen, tracker=None)
    replayed = ("perception", "tracker", "feature", "model")
    configs: dict[str, Any] = {}
    anew: list[str] = []  # the stages named anew, which take the task's settings of them
    for part, (registry, name) in _parts(task, chosen).items():
        if part in replayed:
            cls = registry.factory(name).config_class
            same = names[part] == getattr(chosen, part) and part in saved
            configs[part] = from_saved(cls, saved[part], path=part) if same else cls()
            if not same:
                anew.append(name)
    fresh = [o for o in _stage_settings(task, anew) if o.split(".", 1)[0] in configs]
    for key in parse_overrides(overrides):
        if key not in replayed:
            raise ConfigError(f"override {key}...: a replay runs only the {', '.join(replayed)} stages, "
                              "so only their settings apply")
    _override(configs, (*fresh, *overrides))
    explore = saved.get("loop", {}).get("explore_samples") if isinstance(saved.get("loop"), dict) else None
    if isinstance(explore, int):
        check_model_fit(chosen.model, explore, "the recorded run explored nothing", "replay a run that explored")
        check_fit(chosen.feature, configs["feature"], exploration_percepts(explore),
                  f"the recorded exploration ({explore} samples and the start)",
                  lambda count: "replay a run that explored more")
    return ResolvedRun(task, chosen, seed, configs)


def _parts(task: str, method: Method) -> dict[str, tuple[Registry[Any], str]]:
    """part -> (its registry, its name) for the task and the method's stages (the tracker only when named)."""
    parts = {"task": (TASKS, task), "perception": (PERCEPTIONS, method.perception),
             "feature": (FEATURES, method.feature), "model": (MODELS, method.model),
             "controller": (CONTROLLERS, method.controller)}
    if method.tracker is not None:
        parts["tracker"] = (TRACKERS, method.tracker)
    return parts


def build(run: ResolvedRun, part: str) -> Any:
    """The ``part`` ("task", "perception", "tracker", "feature", "model", "controller") of ``run``,
    built from its registry with its resolved config (the task also with the run's seed); the
    tracker of a method without one is None."""
    if part == "tracker" and run.method.tracker is None:
        return None
    parts = _parts(run.task, run.method)
    if part not in parts:
        raise ConfigError(f"build: unknown part {part!r}; known: {sorted(parts)}")
    registry, name = parts[part]
    registry.require(name)
    factory = registry.factory(name)
    return factory(run.configs[part], seed=run.seed) if part == "task" else factory(run.configs[part])
