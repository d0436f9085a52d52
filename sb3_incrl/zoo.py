"""Train TabularQ with rl-zoo3's own training code: ``python -m sb3_incrl.zoo train ...``.

rl-zoo3 has no plugin hook: its algorithms are the dict ``rl_zoo3.utils.ALGOS``, read when
``rl_zoo3.train.train()`` builds its ``--algo`` choices and when ``ExperimentManager`` builds
the model. This launcher adds ``tabular_q`` to that dict (:func:`register_algorithm`), then
hands the command line to ``rl_zoo3.train.train()`` unchanged, except for:

* ``--env module:EnvId`` becomes ``--env EnvId --gym-packages module`` (rl-zoo3 2.9 checks
  the id against the registry before importing anything); ``sb3_incrl`` is always imported,
  so the project's ``sb3_incrl/...`` ids are registered;
* ``-conf`` defaults to the project's ``zoo_configs/tabular_q.yml``;
* the config section is validated by :mod:`sb3_incrl.config` and built once before rl-zoo3
  starts, so an error names the key and the file and no run folder is made;
* rl-zoo3's eval env ignores the config's ``env_kwargs``: they are passed as
  ``--eval-env-kwargs`` unless ``--env-kwargs`` or ``--eval-env-kwargs`` is given;
* ``-optimize`` (Optuna): :func:`register_algorithm` also puts the ``tabular_q`` sampler and
  converter of :mod:`sb3_incrl.optimize` in rl-zoo3's tables, and checks that an evaluation
  comes after the drift (the objective is the eval reward after it); plots are off
  (``--no-optim-plots``: they would open a browser).

rl-zoo3's eval env gets the same ``env_wrapper`` as training, so its ``DriftSchedule`` would
count the eval env's own steps and (almost) never drift. The launcher swaps rl-zoo3's two eval
callbacks (``EvalCallback`` in training, ``TrialEvalCallback`` in ``-optimize``) for
subclasses of ``sb3-incrl train``'s :class:`~sb3_incrl.train.DriftAwareEval`: the eval env's
own schedule is emptied, and before each evaluation the drifts the first training env has
had are applied to it, so every evaluation (and the objective) sees the layout training is in.

Needs the ``zoo`` extra (``pip install sb3-incrl[zoo]``).
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl import optimize
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.config import (
    ALGO_NAME,
    ConfigError,
    env_folder_name,
    load_config,
    parse_key_values,
    require_env,
    split_env_id,
)
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.train import DEFAULT_CONFIG, DriftAwareEval, check_buildable

USAGE = "usage: python -m sb3_incrl.zoo train --algo tabular_q --env ENV_ID [rl-zoo3 train options]"


def register_algorithm() -> None:
    """Put TabularQ, its Optuna sampler and converter, and the drift-following eval callbacks in
    rl-zoo3's tables (idempotent)."""
    from rl_zoo3 import exp_manager, hyperparams_opt
    from rl_zoo3.utils import ALGOS

    ALGOS.setdefault(ALGO_NAME, TabularQ)
    hyperparams_opt.HYPERPARAMS_SAMPLER.setdefault(ALGO_NAME, optimize.sample_tabular_q_params)
    hyperparams_opt.HYPERPARAMS_CONVERTER.setdefault(ALGO_NAME, optimize.convert_tabular_q_params)  # type: ignore[arg-type]  # rl-zoo3 types its converters' argument as a dict, ours takes any Mapping
    # rl-zoo3 has no hook for its evaluation callbacks: the module's classes are replaced (a subclass each)
    exp_manager.EvalCallback = FollowingEval  # type: ignore[misc, assignment]
    exp_manager.TrialEvalCallback = following_trial_eval_class()  # type: ignore[misc, assignment]
    exp_manager.get_callback_list = tuned_callback_list


def silence_schedules(env: VecEnv) -> None:
    """Empty the DriftSchedules of every env of a DummyVecEnv: it will follow another env's drifts."""
    if not isinstance(env, DummyVecEnv):
        raise ConfigError(f"the eval env must be a DummyVecEnv to follow the training drifts, got {type(env).__name__}")
    for wrapped in env.envs:
        while isinstance(wrapped, gym.Wrapper):
            if isinstance(wrapped, DriftSchedule):
                wrapped.drifts = []
            wrapped = wrapped.env


class FollowingEval(DriftAwareEval):
    """rl-zoo3's EvalCallback whose eval env has the training env's drifts (see the module doc)."""

    def __init__(self, eval_env: VecEnv, **kwargs: Any) -> None:
        super().__init__(eval_env, False, **kwargs)

    def _init_callback(self) -> None:
        super()._init_callback()
        self.follow = self.training_env.has_attr("applied")  # a DriftSchedule is in the training env
        if self.follow:
            silence_schedules(self.eval_env)


def following_trial_eval_class() -> type[BaseCallback]:
    """rl-zoo3's TrialEvalCallback (pruning, the objective) with :class:`FollowingEval`'s drifts."""
    from rl_zoo3.callbacks import TrialEvalCallback

    class FollowingTrialEval(FollowingEval, TrialEvalCallback):
        def __init__(self, eval_env: VecEnv, trial: Any, **kwargs: Any) -> None:
            super().__init__(eval_env, trial=trial, **kwargs)

    return FollowingTrialEval


def tuned_callback_list(hyperparams: dict[str, Any]) -> list[BaseCallback]:
    """rl-zoo3's get_callback_list, with the IncrementalAdapt parameters the sampler just chose."""
    from rl_zoo3.utils import get_callback_list

    adapt = optimize.take_pending_adaptation()
    if adapt is not None:
        hyperparams = {**hyperparams, "callback": optimize.merge_adaptation(hyperparams.get("callback"), adapt)}
    return get_callback_list(hyperparams)


def _known_options() -> argparse.ArgumentParser:
    """The few rl-zoo3 options the launcher reads; everything else passes through untouched."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("-conf", "--conf-file", default=None)
    parser.add_argument("--gym-packages", nargs="+", default=[])
    parser.add_argument("--env-kwargs", nargs="+")
    parser.add_argument("--eval-env-kwargs", nargs="+")
    parser.add_argument("-params", "--hyperparams", nargs="+")
    parser.add_argument("-optimize", "--optimize-hyperparameters", action="store_true")
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1)
    parser.add_argument("--n-evaluations", type=int, default=None)
    parser.add_argument("--no-optim-plots", action="store_true")
    return parser


def literal_overrides(items: Sequence[str] | None) -> dict[str, Any]:
    """The ``-params`` values that are Python literals (rl-zoo3 evals them); others are left to it."""
    overrides = {}
    for item in items or []:
        key, _, text = item.partition(":")
        try:
            overrides[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            continue
    return overrides


def zoo_arguments(argv: Sequence[str]) -> list[str]:
    """Check the config, then return the argument list for ``rl_zoo3.train.train()``."""
    known, rest = _known_options().parse_known_args(list(argv))
    args = ["--algo", known.algo, *rest]
    if known.algo != ALGO_NAME:
        raise ConfigError(
            f"--algo {known.algo!r}: this launcher trains {ALGO_NAME!r}; use rl_zoo3 itself for the others"
        )
    module, _ = split_env_id(known.env)
    env_id = require_env(known.env)
    conf = known.conf_file or DEFAULT_CONFIG
    config = load_config(conf, env_id, literal_overrides(known.hyperparams))
    if known.env_kwargs:  # rl-zoo3 lets --env-kwargs replace the section's env_kwargs
        config.env_kwargs = literal_overrides(known.env_kwargs)
    check_buildable(config, literal_overrides(known.eval_env_kwargs) if known.eval_env_kwargs else config.env_kwargs)
    if known.n_timesteps > 0:
        args += ["-n", str(known.n_timesteps)]
    if known.n_evaluations is not None:
        args += ["--n-evaluations", str(known.n_evaluations)]
    if known.optimize_hyperparameters:
        check_objective_sees_drift(config, known)
        args += ["-optimize", "--no-optim-plots"]
    packages = [*known.gym_packages, "sb3_incrl", *([module] if module else [])]
    args += ["--env", env_id, "-conf", conf, "--gym-packages", *dict.fromkeys(packages)]
    for flag, values in (
        ("--env-kwargs", known.env_kwargs),
        ("--eval-env-kwargs", known.eval_env_kwargs),
        ("-params", known.hyperparams),
    ):
        if values:
            args += [flag, *values]
    if known.env_kwargs is None and known.eval_env_kwargs is None and config.env_kwargs:
        args += ["--eval-env-kwargs", *(f"{key}:{value!r}" for key, value in config.env_kwargs.items())]
    return args


def check_objective_sees_drift(config: Any, known: argparse.Namespace) -> None:
    """``-optimize``: an evaluation must come after the config's first drift (see sb3_incrl.optimize)."""
    n_timesteps = known.n_timesteps if known.n_timesteps > 0 else config.n_timesteps
    n_evaluations = known.n_evaluations or max(1, n_timesteps // 100_000)  # rl-zoo3's default
    drifts = [
        drift
        for spec in config.env_wrappers
        if issubclass(spec.target, DriftSchedule)
        for drift in spec.kwargs.get("drifts", [])
    ]
    optimize.check_drift_is_seen(drifts, n_timesteps, n_evaluations)


def key_value_literals(items: Sequence[str], option: str) -> list[str]:
    """``sb3-incrl train``'s YAML-valued ``key:value`` items as the Python literals rl-zoo3 evaluates."""
    return [f"{key}:{value!r}" for key, value in parse_key_values(list(items), option).items()]


def optimize_from_train_args(args: argparse.Namespace) -> int:
    """``sb3-incrl train -optimize``: rl-zoo3's search through this launcher, with a stored study.

    The study goes to ``--storage`` (default: the journal file ``LOGDIR/tabular_q/ENV_study.log``,
    study ``tabular_q_ENV``) so that ``sb3-incrl train --storage ... --study-name ...`` can train
    with its best trial afterwards.
    """
    env_name = env_folder_name(args.env)
    storage = args.storage or os.path.join(args.log_folder, ALGO_NAME, f"{env_name}_study.log")
    study_name = args.study_name or f"{ALGO_NAME}_{env_name}"
    argv = [
        "--algo",
        ALGO_NAME,
        "--env",
        args.env,
        "-conf",
        args.conf_file,
        "-optimize",
        "-f",
        args.log_folder,
        "--seed",
        str(args.seed),
        "--eval-episodes",
        str(args.eval_episodes),
        "--n-eval-envs",
        str(args.n_eval_envs),
        "--vec-env",
        args.vec_env,
        "--verbose",
        str(args.verbose),
        "--n-trials",
        str(args.n_trials),
        "--n-jobs",
        str(args.n_jobs),
        "--sampler",
        args.sampler,
        "--pruner",
        args.pruner,
        "--n-startup-trials",
        str(args.n_startup_trials),
        "--storage",
        storage,
        "--study-name",
        study_name,
    ]
    if args.n_timesteps > 0:
        argv += ["-n", str(args.n_timesteps)]
    if args.n_evaluations is not None:
        argv += ["--n-evaluations", str(args.n_evaluations)]
    for flag, items in (
        ("--env-kwargs", args.env_kwargs),
        ("--eval-env-kwargs", args.eval_env_kwargs),
        ("-params", args.hyperparams),
    ):
        if items:
            try:
                argv += [flag, *key_value_literals(items, flag)]
            except ConfigError as err:
                print(f"sb3-incrl train: error: {err}", file=sys.stderr)
                return 2
    status = main(["train", *argv])
    if status == 0:
        print(
            f"Train with the best trial: sb3-incrl train --env {args.env} -conf {args.conf_file} "
            f"--storage {storage} --study-name {study_name}"
        )
    return status


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "train":
        print(USAGE, file=sys.stderr)
        return 2
    try:
        import rl_zoo3.train
    except ImportError as err:
        print(f"sb3_incrl.zoo: error: rl-zoo3 is not installed ({err}); pip install 'sb3-incrl[zoo]'", file=sys.stderr)
        return 2
    try:
        zoo_argv = zoo_arguments(argv[1:])
    except ConfigError as err:
        print(f"sb3_incrl.zoo: error: {err}", file=sys.stderr)
        return 2
    register_algorithm()
    saved_argv = sys.argv
    sys.argv = ["rl_zoo3.train", *zoo_argv]
    try:
        rl_zoo3.train.train()
    finally:
        sys.argv = saved_argv
    return 0


if __name__ == "__main__":
    sys.exit(main())
