"""rl-zoo style YAML configs for ``TabularQ``: safe loading, validation and resolution.

A config file maps env ids to sections in rl-zoo3's hyperparameter format (``policy``,
``n_timesteps``, ``n_envs``, ``learning_rate`` with ``lin_X`` schedules, ``env_kwargs``,
``env_wrapper``, ``callback`` ... and TabularQ's own arguments). The same file drives
``sb3-incrl train`` and rl-zoo3 (``python -m sb3_incrl.zoo train``), so everything here
checks the file *before* any run folder is made or any step is taken:

* the YAML is read with a safe loader (no Python object can be built from a tag);
* classes are resolved only from dotted import paths given as strings, never evaluated;
* an unknown key, a wrong type or a missing env id raises :class:`ConfigError` naming the
  key, the file and what is allowed.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecEnvWrapper

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.validation import UNIT_OPEN_LOW, is_integer, is_number

#: the name of the algorithm in rl-zoo3's table and in run folders
ALGO_NAME = "tabular_q"

#: TabularQ arguments that come from the command line, never from the file
CLI_ONLY = {
    "env": "--env",
    "tensorboard_log": "--tensorboard-log",
    "seed": "--seed",
    "verbose": "--verbose",
    "device": "(always cpu)",
    "_init_setup_model": "(internal)",
}

#: keys rl-zoo3 consumes itself before building the model (with what each must be)
RUN_KEYS = {
    "n_timesteps": "a positive integer (1e6 may be written 1.0e6)",
    "n_envs": "an integer >= 1",
    "env_kwargs": "a mapping of keyword arguments for gym.make",
    "monitor_kwargs": "a mapping of keyword arguments for Monitor",
    "env_wrapper": "a dotted path, {dotted.path: {kwargs}} or a list of those",
    "vec_env_wrapper": "a dotted path, {dotted.path: {kwargs}} or a list of those",
    "callback": "a dotted path, {dotted.path: {kwargs}} or a list of those",
    "normalize": "false (VecNormalize needs Box observations)",
    "frame_stack": "absent (frame stacking needs Box observations)",
}

LINEAR_PREFIX = "lin_"


class ConfigError(ValueError):
    """A config problem, raised before training; the message names the file, section and key."""


def _algorithm_defaults() -> dict[str, Any]:
    """TabularQ's config-settable arguments and their defaults (so the check follows the class)."""
    params = inspect.signature(TabularQ.__init__).parameters
    return {name: p.default for name, p in params.items() if name != "self" and name not in CLI_ONLY}


ALGORITHM_DEFAULTS = _algorithm_defaults()
ALLOWED_KEYS = sorted({*ALGORITHM_DEFAULTS, *RUN_KEYS})


class _SafeLoader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads the ``OrderedDict`` tag rl-zoo3 writes in config.yml,
    as a plain dict: no other Python tag is accepted."""


def _ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> dict[Any, Any]:
    """rl-zoo3's form: ``!!python/object/apply:collections.OrderedDict [[[key, value], ...]]``."""
    if not (isinstance(node, yaml.SequenceNode) and len(node.value) == 1):
        raise yaml.constructor.ConstructorError(None, None, "unexpected form of an OrderedDict tag", node.start_mark)
    return dict(loader.construct_sequence(node.value[0], deep=True))


_SafeLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict", _ordered_dict)


def load_yaml(path: str | os.PathLike) -> Any:
    """Read a YAML file with the safe loader; any failure is a ConfigError naming the file."""
    try:
        with open(path, encoding="utf-8") as handle:
            return yaml.load(handle, Loader=_SafeLoader)  # noqa: S506 (a SafeLoader subclass)
    except OSError as err:
        raise ConfigError(f"cannot read the config file {os.fspath(path)!r}: {err.strerror}") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{os.fspath(path)}: not a valid safe YAML file (Python tags are refused): {err}") from err


def split_env_id(env_id: str) -> tuple[str | None, str]:
    """``"module:EnvId"`` -> (module, EnvId), as gymnasium.make reads it; a plain id -> (None, id)."""
    if env_id.count(":") > 1:
        raise ConfigError(f"env id {env_id!r} has more than one ':'; use EnvId or module:EnvId")
    module, _, plain = env_id.rpartition(":")
    return module or None, plain


def env_folder_name(env_id: str) -> str:
    """rl-zoo3's folder name of an env id (huggingface_sb3.EnvironmentName): '/' -> '-'."""
    return split_env_id(env_id)[1].replace("/", "-")


def require_env(env_id: str) -> str:
    """Import the module of a ``module:EnvId`` id and check the id is registered; return EnvId."""
    module, plain = split_env_id(env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ConfigError(f"env id {env_id!r}: cannot import module {module!r}: {err}") from err
    if plain not in gym.registry:
        close = difflib.get_close_matches(plain, list(gym.registry), n=3)
        raise ConfigError(
            f"env id {plain!r} is not registered with gymnasium"
            + (f"; did you mean {close}?" if close else "")
            + " (ids of this project start with 'sb3_incrl/'; other packages: use module:EnvId)"
        )
    return plain


def select_section(hyperparams: Any, env_id: str, path: str | os.PathLike) -> dict[str, Any]:
    """The section of ``env_id`` (or rl-zoo3's fallback ``default``), as a new dict."""
    where = os.fspath(path)
    if not isinstance(hyperparams, Mapping):
        raise ConfigError(f"{where}: the top level must map env ids to sections, got {type(hyperparams).__name__}")
    key = env_id if env_id in hyperparams else ("default" if "default" in hyperparams else None)
    if key is None:
        raise ConfigError(
            f"{where}: no section for env id {env_id!r} (nor a 'default' one); "
            f"sections in the file: {sorted(map(str, hyperparams))}"
        )
    section = hyperparams[key]
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where}: section {key!r} must be a mapping of hyperparameters, got {section!r}")
    return dict(section)


def parse_key_values(items: list[str] | None, option: str) -> dict[str, Any]:
    """``key:value`` items (``-params``, ``--env-kwargs``) with YAML values, never ``eval``."""
    parsed: dict[str, Any] = {}
    for item in items or []:
        key, sep, text = item.partition(":")
        if not sep or not key:
            raise ConfigError(f"{option}: {item!r} is not key:value (e.g. learning_rate:0.1)")
        try:
            parsed[key] = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ConfigError(f"{option}: the value of {key!r} is not valid YAML: {text!r} ({err})") from err
    return parsed


@dataclass
class ObjectSpec:
    """A class named by a dotted path, with its keyword arguments from the file."""

    path: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    target: Any = None


@dataclass
class RunConfig:
    """A validated section: what the runner consumes, and TabularQ's keyword arguments."""

    env_id: str
    source: str
    hyperparams: dict[str, Any]
    n_timesteps: int
    n_envs: int
    env_kwargs: dict[str, Any]
    monitor_kwargs: dict[str, Any]
    env_wrappers: list[ObjectSpec]
    vec_env_wrappers: list[ObjectSpec]
    callbacks: list[ObjectSpec]
    algorithm_kwargs: dict[str, Any]
    overridden: frozenset[str] = frozenset()

    def origin(self, message: str) -> str:
        """Where an error about ``key=...`` comes from: ``-params`` or the file's section."""
        if any(message.startswith(f"{key}=") for key in self.overridden):
            return "-params"
        return f"{self.source} [{self.env_id}]"


def resolve_dotted(path: Any, where: str) -> Any:
    """Import ``package.module.Name``: the only way a config names a class."""
    if not isinstance(path, str) or "." not in path:
        raise ConfigError(f"{where}: {path!r} must be a dotted import path such as 'package.module.Name'")
    module_name, _, attribute = path.rpartition(".")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(f"{where}: cannot import module {module_name!r} of {path!r}: {err}") from err
    if not hasattr(module, attribute):
        raise ConfigError(f"{where}: module {module_name!r} has no attribute {attribute!r}")
    return getattr(module, attribute)


def _object_specs(value: Any, where: str, kind: type) -> list[ObjectSpec]:
    """rl-zoo3's wrapper/callback syntax -> specs whose target is a subclass of ``kind``."""
    items = value if isinstance(value, list) else [value]
    specs = []
    for item in items:
        if isinstance(item, Mapping):
            if len(item) != 1:
                raise ConfigError(
                    f"{where}: {dict(item)!r} must have exactly one key, the dotted path (check the indentation)"
                )
            path, kwargs = next(iter(item.items()))
            kwargs = {} if kwargs is None else kwargs
            if not isinstance(kwargs, Mapping):
                raise ConfigError(f"{where}: the arguments of {path!r} must be a mapping, got {kwargs!r}")
        else:
            path, kwargs = item, {}
        target = resolve_dotted(path, where)
        if not (isinstance(target, type) and issubclass(target, kind)):
            raise ConfigError(f"{where}: {path!r} is not a subclass of {kind.__module__}.{kind.__qualname__}")
        specs.append(ObjectSpec(path, dict(kwargs), target))
    return specs


def linear_schedule(value: str, where: str) -> LinearSchedule:
    """rl-zoo3's ``lin_X``: X at the start, 0 at the end (progress_remaining * X)."""
    try:
        initial = float(value[len(LINEAR_PREFIX) :])
    except ValueError:
        raise ConfigError(f"{where}: {value!r} is not lin_X with X a number (e.g. lin_0.1)") from None
    if not UNIT_OPEN_LOW.contains(initial):
        raise ConfigError(f"{where}: {value!r}: the initial learning rate X must be in (0, 1]")
    return LinearSchedule(initial, 0.0, 1.0)


def _check_type(key: str, value: Any, where: str) -> None:
    """A TabularQ argument must have the type of its default (None defaults accept anything)."""
    default = ALGORITHM_DEFAULTS[key]
    if default is None or default is inspect.Parameter.empty:
        return
    if isinstance(default, float):
        ok, allowed = is_number(value), "a number"
    elif isinstance(default, bool):
        ok, allowed = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, allowed = is_integer(value), "an integer"
    else:
        ok, allowed = isinstance(value, type(default)), f"a {type(default).__name__}"
    if not ok:
        raise ConfigError(f"{where}: {key}={value!r} has the wrong type; allowed: {allowed}")


def _positive_int(key: str, value: Any, where: str, minimum: int) -> int:
    if is_number(value) and float(value).is_integer() and value >= minimum:
        return int(value)
    raise ConfigError(f"{where}: {key}={value!r} has the wrong type or value; allowed: {RUN_KEYS[key]}")


def _mapping(key: str, value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        extra = " (strings are not evaluated as Python)" if isinstance(value, str) else ""
        raise ConfigError(
            f"{where}: {key}={value!r} must be a mapping{extra}; allowed: {RUN_KEYS.get(key, 'a mapping')}"
        )
    return dict(value)


def _policy(value: Any, where: str) -> Any:
    if isinstance(value, str) and value in TabularQ.policy_aliases:
        return value
    if isinstance(value, str) and "." in value:
        target = resolve_dotted(value, where)
        if isinstance(target, type) and issubclass(target, BasePolicy):
            return target
        raise ConfigError(f"{where}: policy {value!r} is not a stable_baselines3 BasePolicy subclass")
    raise ConfigError(
        f"{where}: policy={value!r}; allowed: {sorted(TabularQ.policy_aliases)} or a dotted path to a policy class"
    )


def validate_section(
    section: Mapping[str, Any], env_id: str, source: str, overridden: frozenset[str] = frozenset()
) -> RunConfig:
    """Check every key of a section and resolve its classes; raise ConfigError on the first problem.

    ``overridden`` names the keys that came from ``-params``, so their errors point there.
    """
    algorithm_kwargs: dict[str, Any] = {}

    def where(key: str) -> str:
        return "-params" if key in overridden else f"{source} [{env_id}]"

    for key, value in section.items():
        if key in CLI_ONLY:
            raise ConfigError(
                f"{where(key)}: key {key!r} is set by the command line {CLI_ONLY[key]}, not in the config"
            )
        if key not in RUN_KEYS and key not in ALGORITHM_DEFAULTS:
            close = difflib.get_close_matches(str(key), ALLOWED_KEYS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{where(key)}: unknown key {key!r}{hint}; allowed keys: {ALLOWED_KEYS}")
        if key in RUN_KEYS:
            continue
        if key == "learning_rate" and isinstance(value, str):
            if not value.startswith(LINEAR_PREFIX):
                raise ConfigError(f"{where(key)}: learning_rate={value!r}; allowed: a number in (0, 1] or lin_X")
            algorithm_kwargs[key] = linear_schedule(value, f"{where(key)}: learning_rate")
            continue
        if key == "policy":
            algorithm_kwargs[key] = _policy(value, f"{where(key)}: policy")
            continue
        if key == "policy_kwargs":
            algorithm_kwargs[key] = _mapping(key, value, where(key))
            continue
        _check_type(key, value, where(key))
        algorithm_kwargs[key] = value
    if "policy" not in section:
        raise ConfigError(f"{where('policy')}: the key 'policy' is required (e.g. policy: TabularPolicy)")
    if "n_timesteps" not in section:
        raise ConfigError(f"{where('n_timesteps')}: the key 'n_timesteps' is required ({RUN_KEYS['n_timesteps']})")
    if section.get("normalize"):
        raise ConfigError(
            f"{where('normalize')}: normalize={section['normalize']!r} cannot apply: VecNormalize needs Box "
            "observations and TabularQ's are Discrete state indices; remove the key or set it to false"
        )
    if section.get("frame_stack") not in (None, 0, False):
        raise ConfigError(
            f"{where('frame_stack')}: frame_stack={section['frame_stack']!r} cannot apply: frame stacking needs Box "
            "observations and TabularQ's are Discrete state indices; remove the key"
        )
    return RunConfig(
        env_id=env_id,
        source=source,
        hyperparams=dict(section),
        n_timesteps=_positive_int("n_timesteps", section["n_timesteps"], where("n_timesteps"), 1),
        n_envs=_positive_int("n_envs", section.get("n_envs", 1), where("n_envs"), 1),
        env_kwargs=_mapping("env_kwargs", section.get("env_kwargs"), where("env_kwargs")),
        monitor_kwargs=_mapping("monitor_kwargs", section.get("monitor_kwargs"), where("monitor_kwargs")),
        env_wrappers=_object_specs(section["env_wrapper"], f"{where('env_wrapper')}: env_wrapper", gym.Wrapper)
        if section.get("env_wrapper") is not None
        else [],
        vec_env_wrappers=_object_specs(
            section["vec_env_wrapper"], f"{where('vec_env_wrapper')}: vec_env_wrapper", VecEnvWrapper
        )
        if section.get("vec_env_wrapper") is not None
        else [],
        callbacks=_object_specs(section["callback"], f"{where('callback')}: callback", BaseCallback)
        if section.get("callback") is not None
        else [],
        algorithm_kwargs=algorithm_kwargs,
        overridden=overridden,
    )


def load_config(path: str | os.PathLike, env_id: str, overrides: Mapping[str, Any] | None = None) -> RunConfig:
    """Read ``path``, take the section of ``env_id``, apply ``-params`` overrides, validate."""
    section = select_section(load_yaml(path), env_id, path)
    section.update(overrides or {})
    return validate_section(section, env_id, os.fspath(path), frozenset(overrides or ()))


def instantiate(spec: ObjectSpec, where: str, *args: Any) -> Any:
    """Build ``spec.target(*args, **spec.kwargs)``; a bad argument becomes a ConfigError naming it."""
    try:
        return spec.target(*args, **spec.kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {spec.path} with {spec.kwargs!r}: {err}") from err


def wrapper_function(specs: list[ObjectSpec], where: str) -> Callable[[Any], Any] | None:
    """One function applying the wrappers in order (rl-zoo3's ``wrapper_class``), or None."""
    if not specs:
        return None

    def wrap(env: Any) -> Any:
        for spec in specs:
            env = instantiate(spec, where, env)
        return env

    return wrap
