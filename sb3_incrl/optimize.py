"""Hyperparameter search for TabularQ + IncrementalAdapt with Optuna, in rl-zoo3's form.

rl-zoo3's ``-optimize`` asks two functions per algorithm: a *sampler* ``(trial, n_actions,
n_envs, additional_args) -> model kwargs`` (``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER``)
and a *converter* ``trial.params -> hyperparameters`` used when a stored trial is loaded back
(``HYPERPARAMS_CONVERTER``). :mod:`sb3_incrl.zoo` registers the two below under ``tabular_q``.

The search covers TabularQ's learning rate, discount and exploration (scheme and schedule)
and the scheme's own knobs: the detector (``uniform``, with its ``rho``, or ``local-route``) and
the neighbourhood update's ``m`` and ``theta`` (:func:`adaptation_kwargs` writes them as the
strategy objects' YAML form). rl-zoo3 passes the sampler's result to the model's
constructor only, so the adaptation parameters travel separately: the sampler leaves them
with :func:`take_pending_adaptation`, which the launcher's callback builder applies to the
section's IncrementalAdapt entry (:func:`merge_adaptation`) for that trial.

This module needs optuna only for the objects rl-zoo3 hands it; it imports neither optuna
nor rl-zoo3 itself.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.config import ConfigError, resolve_dotted

#: the dotted path the YAML names the scheme's callback by
ADAPT_PATH = "sb3_incrl.callbacks.IncrementalAdapt"
#: trial parameter names that belong to IncrementalAdapt rather than TabularQ
ADAPT_PARAMS = ("m", "rho", "theta", "detector")

_pending = threading.local()  # rl-zoo3 runs sampler and callback builder in one thread per job


#: the detectors searched: the paper's (with its rho) and the directed local one with the route check
DETECTORS = ("uniform", "local-route")


def adaptation_kwargs(params: Mapping[str, Any]) -> dict[str, Any]:
    """IncrementalAdapt's keyword arguments (strategy objects in their YAML form) from raw trial params."""
    detector = params.get("detector", "uniform")
    return {
        "test": "exact",
        "detector": {"uniform": {"rho": params["rho"]}} if detector == "uniform" else detector,
        "update": {"neighbourhood": {"m": params["m"], "theta": params["theta"]}},
    }


def sample_params(trial: Any) -> dict[str, Any]:
    """Suggest one point of the search space; returns ``trial.params``-style raw values.

    Ranges: alpha log-uniform in [0.02, 1] (the paper's 0.01 needs millions of steps on the
    mazes); 1 - gamma log-uniform in [0.005, 0.2]; epsilon-greedy's decay fraction and final
    epsilon, or softmax's temperatures on the +-100 reward scale; m in [0, 20] (Maze-v0 needs
    >= 10 right after the paper's drift, SimpleMaze-v0 >= 2); the detector, and for the uniform one rho in
    [0.7, 0.99] (full coverage is impossible when a drift seals cells off); theta log-uniform in [1e-4, 1].
    """
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 0.02, 1.0, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.005, 0.2, log=True),
        "exploration": trial.suggest_categorical("exploration", ["epsilon_greedy", "softmax"]),
        "exploration_fraction": trial.suggest_float("exploration_fraction", 0.05, 0.6),
    }
    if params["exploration"] == "epsilon_greedy":
        params["exploration_final_eps"] = trial.suggest_float("exploration_final_eps", 0.0, 0.2)
    else:
        params["exploration_initial_temperature"] = trial.suggest_float(
            "exploration_initial_temperature", 1.0, 100.0, log=True
        )
        params["exploration_final_temperature"] = trial.suggest_float(
            "exploration_final_temperature", 0.05, 1.0, log=True
        )
    params["m"] = trial.suggest_int("m", 0, 20)
    params["theta"] = trial.suggest_float("theta", 1e-4, 1.0, log=True)
    params["detector"] = trial.suggest_categorical("detector", list(DETECTORS))
    if params["detector"] == "uniform":
        params["rho"] = trial.suggest_float("rho", 0.7, 0.99)
    return params


def convert_tabular_q_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """rl-zoo3's converter: raw trial params -> config-section hyperparameters.

    TabularQ's keys as the section writes them (``gamma = 1 - one_minus_gamma``), plus
    ``callback: [{sb3_incrl.callbacks.IncrementalAdapt: {test, detector, update}}]`` (:func:`adaptation_kwargs`).
    """
    hyperparams = {key: value for key, value in params.items() if key not in (*ADAPT_PARAMS, "one_minus_gamma")}
    hyperparams["gamma"] = 1.0 - params["one_minus_gamma"]
    hyperparams["callback"] = [{ADAPT_PATH: adaptation_kwargs(params)}]
    return hyperparams


def sample_tabular_q_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """rl-zoo3's sampler: TabularQ's kwargs for this trial; the adaptation part waits for the callbacks."""
    hyperparams = convert_tabular_q_params(sample_params(trial))
    _pending.adaptation = next(iter(hyperparams.pop("callback")[0].values()))
    trial.set_user_attr("gamma", hyperparams["gamma"])
    return hyperparams


def take_pending_adaptation() -> dict[str, Any] | None:
    """The IncrementalAdapt kwargs the last sampler call in this thread chose (once), else None."""
    return _pending.__dict__.pop("adaptation", None)


def _is_adapt_entry(entry: Any) -> bool:
    path = next(iter(entry)) if isinstance(entry, Mapping) and len(entry) == 1 else entry
    if not isinstance(path, str) or "." not in path:
        return False
    target = resolve_dotted(path, "callback")
    return isinstance(target, type) and issubclass(target, IncrementalAdapt)


def merge_adaptation(callback: Any, adapt: Mapping[str, Any]) -> list[Any]:
    """A section's ``callback`` value with ``adapt`` merged into its IncrementalAdapt entries.

    The section's other IncrementalAdapt arguments are kept, and so are the parameters of a strategy object
    both name (``detector: {uniform: {max_steps: ...}}`` beside the trial's ``rho``); with no IncrementalAdapt
    entry, one is appended.
    """
    entries = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
    merged, found = [], False
    for entry in entries:
        if _is_adapt_entry(entry):
            path, kwargs = next(iter(entry.items())) if isinstance(entry, Mapping) else (entry, {})
            merged.append({path: deep_merge(kwargs or {}, adapt)})
            found = True
        else:
            merged.append(entry)
    return merged if found else [*merged, {ADAPT_PATH: dict(adapt)}]


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over``'s entries, mappings that both hold merged in turn."""
    merged = dict(base)
    for key, value in over.items():
        both = isinstance(value, Mapping) and isinstance(merged.get(key), Mapping)
        merged[key] = deep_merge(merged[key], value) if both else value
    return merged


def study_overrides(storage: str, study_name: str, trial_id: int | None, section: Mapping[str, Any]) -> dict[str, Any]:
    """The ``-params``-style overrides of a stored trial (the best one if ``trial_id`` is None).

    ``storage`` is an Optuna URL (``sqlite:///study.db``) or a journal file (``*.log``), as
    rl-zoo3's ``--storage``; the IncrementalAdapt parameters merge into the section's entry.
    """
    import optuna
    import optuna.storages.journal

    backend: Any = storage
    if storage.endswith(".log"):
        backend = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    try:
        study = optuna.load_study(study_name=study_name, storage=backend)
    except KeyError as err:
        raise ConfigError(f"--study-name {study_name!r}: no such study in {storage!r}") from err
    if trial_id is None:
        trial = study.best_trial
    else:
        numbers = [t.number for t in study.trials]
        if trial_id not in numbers:
            raise ConfigError(f"--trial-id {trial_id}: study {study_name!r} has trials {numbers}")
        trial = study.trials[numbers.index(trial_id)]
    hyperparams = convert_tabular_q_params(trial.params)
    adapt = next(iter(hyperparams.pop("callback")[0].values()))
    return {**hyperparams, "callback": merge_adaptation(section.get("callback"), adapt)}


def check_drift_is_seen(drifts: list[Mapping[str, Any]], n_timesteps: int, n_evaluations: int) -> None:
    """The objective is the eval reward after the drift: the last evaluation must come after one.

    rl-zoo3 evaluates at multiples of ``n_timesteps // n_evaluations``; an ``at_episode`` drift
    cannot be placed in steps beforehand and is accepted.
    """
    if not drifts or any("at_episode" in drift for drift in drifts):
        return
    first = min(drift["at_timestep"] for drift in drifts)
    last = n_evaluations * (n_timesteps // n_evaluations)
    if first >= last:
        raise ConfigError(
            f"-optimize: the objective is the eval reward after the drift, but the first drift is at step {first} "
            f"and the last evaluation at step {last} (-n {n_timesteps}, {n_evaluations} evaluations): "
            f"give -n > {first} (e.g. -n {2 * first}) or an earlier drift"
        )
