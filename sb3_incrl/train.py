"""``sb3-incrl train``: train TabularQ from an rl-zoo style YAML config, as rl-zoo3 would.

Flags and output layout mirror rl-zoo3's ``train.py``::

    LOGDIR/tabular_q/ENV_k/             k = 1 + the largest run number already there
        ENV.zip                         the final model
        0.monitor.csv ...               one Monitor log per training env
        best_model.zip, evaluations.npz EvalCallback (with --eval-freq > 0)
        rl_model_N_steps.zip            CheckpointCallback (with --save-freq > 0)
        adaptation_history.json         IncrementalAdapt's per-drift record, if it is used
        ENV/config.yml, args.yml, command.txt

(``ENV`` is the env id with '/' replaced by '-'.) Differences from rl-zoo3, all for safety:
``-params`` and ``--env-kwargs`` values are YAML, not evaluated Python; the eval env gets the
config's ``env_kwargs`` unless ``--eval-env-kwargs`` is given; every config error is reported
before the run folder exists; a run folder is never reused.
"""

from __future__ import annotations

import argparse
import importlib.resources
import os
import sys
import tempfile
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.config import (
    ALGO_NAME,
    ConfigError,
    RunConfig,
    env_folder_name,
    instantiate,
    load_config,
    load_yaml,
    parse_key_values,
    require_env,
    select_section,
    wrapper_function,
)
from sb3_incrl.envs.drift import DriftSchedule, apply_drift
from sb3_incrl.vec_env import TabularVecEnv

#: the shipped config (zoo_configs/ is installed as sb3_incrl.zoo_configs, editable or not)
DEFAULT_CONFIG = str(importlib.resources.files("sb3_incrl.zoo_configs").joinpath("tabular_q.yml"))
#: "dummy" is SB3's DummyVecEnv without its per-step deep copies (integer observations)
VEC_ENVS: dict[str, type[DummyVecEnv] | type[SubprocVecEnv]] = {"dummy": TabularVecEnv, "subproc": SubprocVecEnv}
HISTORY_FILE = "adaptation_history.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algo", default=ALGO_NAME, choices=[ALGO_NAME], help="RL algorithm")
    parser.add_argument("--env", required=True, help="environment id (EnvId or module:EnvId)")
    parser.add_argument("-conf", "--conf-file", default=DEFAULT_CONFIG, help="YAML file of hyperparameters per env id")
    parser.add_argument("-tb", "--tensorboard-log", default="", help="TensorBoard log dir (TB/ENV/TabularQ_1/)")
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1, help="override n_timesteps of the config")
    parser.add_argument("--eval-freq", type=int, default=25_000, help="evaluate every n steps (<= 0: never)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--n-eval-envs", type=int, default=1, help="number of evaluation envs")
    parser.add_argument("--save-freq", type=int, default=-1, help="checkpoint every n steps (<= 0: never)")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder")
    parser.add_argument("--seed", type=int, default=-1, help="random seed (< 0: draw one and record it)")
    parser.add_argument("--vec-env", default="dummy", choices=sorted(VEC_ENVS), help="VecEnv type")
    parser.add_argument("--log-interval", type=int, default=-1, help="episodes between logs (-1: algorithm default)")
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: training info")
    parser.add_argument(
        "--env-kwargs", nargs="+", metavar="KEY:VALUE", help="replace the config's env_kwargs (YAML values)"
    )
    parser.add_argument(
        "--eval-env-kwargs", nargs="+", metavar="KEY:VALUE", help="env kwargs of the eval env (default: env_kwargs)"
    )
    parser.add_argument(
        "-params", "--hyperparams", nargs="+", metavar="KEY:VALUE", help="override hyperparameters (YAML values)"
    )
    parser.add_argument("-P", "--progress", action="store_true", help="show a progress bar (tqdm and rich)")
    add_optimize_arguments(parser)


def add_optimize_arguments(parser: argparse.ArgumentParser) -> None:
    """rl-zoo3's Optuna flags: ``-optimize`` runs rl-zoo3's search (extra: zoo); ``--storage`` +
    ``--study-name`` [+ ``--trial-id``] without ``-optimize`` train with a stored trial's parameters."""
    group = parser.add_argument_group("hyperparameter search (rl-zoo3 + Optuna, see docs/configs.md)")
    group.add_argument(
        "-optimize", "--optimize-hyperparameters", action="store_true", help="run rl-zoo3's Optuna search"
    )
    group.add_argument("--n-trials", type=int, default=10, help="trials of the search")
    group.add_argument("--n-jobs", type=int, default=1, help="parallel trials")
    group.add_argument("--sampler", default="tpe", choices=["random", "tpe"], help="Optuna sampler")
    group.add_argument("--pruner", default="median", choices=["halving", "median", "none"], help="Optuna pruner")
    group.add_argument("--n-startup-trials", type=int, default=10, help="random trials before the sampler's own")
    group.add_argument(
        "--n-evaluations", type=int, default=None, help="evaluations per trial (default: one per 100k steps)"
    )
    group.add_argument(
        "--storage",
        default=None,
        help="Optuna storage: URL or journal FILE.log (-optimize default: LOGDIR/tabular_q/ENV_study.log)",
    )
    group.add_argument("--study-name", default=None, help="study name (-optimize default: tabular_q_ENV)")
    group.add_argument("--trial-id", type=int, default=None, help="trial to load (default: the best one)")


def prepare(args: argparse.Namespace) -> tuple[RunConfig, dict[str, Any]]:
    """Read and check everything the run needs; return the config and the eval env kwargs."""
    env_id = require_env(args.env)
    overrides = parse_key_values(args.hyperparams, "-params")
    if args.storage is not None:  # a stored Optuna trial, then -params on top
        if args.study_name is None:
            raise ConfigError("--storage needs --study-name (the study whose trial to load)")
        from sb3_incrl.optimize import study_overrides

        section = select_section(load_yaml(args.conf_file), env_id, args.conf_file)
        overrides = {**study_overrides(args.storage, args.study_name, args.trial_id, section), **overrides}
    config = load_config(args.conf_file, env_id, overrides)
    if args.env_kwargs is not None:
        config.env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
        config.hyperparams["env_kwargs"] = config.env_kwargs
    if args.n_timesteps > 0:
        config.n_timesteps = args.n_timesteps
    for flag in ("n_eval_envs", "eval_episodes"):
        if getattr(args, flag) < 1:
            raise ConfigError(f"--{flag.replace('_', '-')}={getattr(args, flag)} must be >= 1")
    eval_kwargs = (
        config.env_kwargs
        if args.eval_env_kwargs is None
        else parse_key_values(args.eval_env_kwargs, "--eval-env-kwargs")
    )
    check_buildable(config, eval_kwargs)
    return config, eval_kwargs


def make_envs(
    config: RunConfig,
    n_envs: int,
    seed: int | None,
    env_kwargs: dict[str, Any],
    monitor_dir: str | None = None,
    vec_env_cls: type[DummyVecEnv] | type[SubprocVecEnv] = TabularVecEnv,
    follow_drifts: bool = False,
) -> VecEnv:
    """The VecEnv rl-zoo3's ExperimentManager.create_envs would build (Monitor, then wrappers).

    ``follow_drifts`` leaves out the DriftSchedule wrappers: the env of :class:`DriftAwareEval`
    gets the training env's drifts instead of counting its own steps.
    """
    where = f"{config.source} [{config.env_id}]"
    wrappers = [spec for spec in config.env_wrappers if not (follow_drifts and issubclass(spec.target, DriftSchedule))]
    try:
        env = make_vec_env(
            config.env_id,
            n_envs=n_envs,
            seed=seed,
            env_kwargs=env_kwargs,
            monitor_dir=monitor_dir,
            wrapper_class=wrapper_function(wrappers, f"{where}: env_wrapper"),
            vec_env_cls=vec_env_cls,
            monitor_kwargs=config.monitor_kwargs,
        )
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: env_kwargs={env_kwargs!r} for {config.env_id}: {err}") from err
    for spec in config.vec_env_wrappers:
        env = instantiate(spec, f"{where}: vec_env_wrapper", env)
    return env


class DriftAwareEval(EvalCallback):
    """EvalCallback whose env has the drifts the first training env has had so far.

    rl-zoo3 gives its eval env the same DriftSchedule, which then counts the eval env's own
    episodes and steps, so it drifts at another moment than training (or never). Here the eval
    env has no schedule; before each evaluation the drifts training applied since the last one
    are applied to every eval env (a DummyVecEnv), in the same order.
    """

    def __init__(self, eval_env: VecEnv, follow_drifts: bool, **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self.follow = follow_drifts
        self.followed = 0

    def _on_step(self) -> bool:
        if self.follow and self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.follow_drifts()
        return super()._on_step()

    def follow_drifts(self) -> None:
        applied = len(self.training_env.get_attr("applied", [0])[0])
        if applied > self.followed:
            drifts = self.training_env.get_attr("drifts", [0])[0]
            for drift in drifts[self.followed : applied]:
                for env in self.eval_env.get_attr("unwrapped"):
                    apply_drift(env, drift)
            self.followed = applied


def make_callbacks(config: RunConfig, run_dir: str | None) -> list[BaseCallback]:
    """The config's callbacks; an IncrementalAdapt without history_path writes it in the run folder."""
    callbacks = [instantiate(spec, f"{config.source} [{config.env_id}]: callback") for spec in config.callbacks]
    for callback in callbacks:
        if run_dir is not None and isinstance(callback, IncrementalAdapt) and callback.history_path is None:
            callback.history_path = os.path.join(run_dir, HISTORY_FILE)
    return callbacks


def make_model(config: RunConfig, env: VecEnv, seed: int | None, tensorboard_log: str | None, verbose: int) -> TabularQ:
    try:
        return TabularQ(env=env, seed=seed, tensorboard_log=tensorboard_log, verbose=verbose, **config.algorithm_kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{config.origin(str(err))}: {err}") from err


def check_buildable(config: RunConfig, eval_env_kwargs: dict[str, Any]) -> None:
    """Build the envs, callbacks and model once without writing anything: every error shows now."""
    make_callbacks(config, None)
    with tempfile.TemporaryDirectory() as monitor_dir:  # a Monitor with a file, as in the run
        env = make_envs(config, 1, 0, config.env_kwargs, monitor_dir)
        try:
            make_model(config, env, 0, None, 0)
        finally:
            env.close()
    make_envs(config, 1, 0, eval_env_kwargs, follow_drifts=True).close()


def latest_run_id(algo_dir: str, env_name: str) -> int:
    """Largest k of the ``ENV_k`` folders (rl-zoo3's get_latest_run_id), 0 if none."""
    if not os.path.isdir(algo_dir):
        return 0
    ids = [entry[len(env_name) + 1 :] for entry in os.listdir(algo_dir) if entry.startswith(env_name + "_")]
    return max((int(k) for k in ids if k.isdigit()), default=0)


def new_run_folder(log_folder: str, env_name: str) -> str:
    """Create ``LOGDIR/tabular_q/ENV_k`` with a k never used: an existing folder is never reused."""
    algo_dir = os.path.join(log_folder, ALGO_NAME)
    os.makedirs(algo_dir, exist_ok=True)
    run_id = latest_run_id(algo_dir, env_name) + 1
    while True:
        path = os.path.join(algo_dir, f"{env_name}_{run_id}")
        try:
            os.mkdir(path)
            return path
        except FileExistsError:  # another run took it in the meantime
            run_id += 1


def save_run_files(params_dir: str, config: RunConfig, args: argparse.Namespace) -> None:
    """config.yml (the section as used, overrides applied), args.yml and command.txt, as rl-zoo3."""
    os.makedirs(params_dir)
    hyperparams = {**config.hyperparams, "n_timesteps": config.n_timesteps}
    with open(os.path.join(params_dir, "config.yml"), "w") as handle:
        yaml.safe_dump(dict(sorted(hyperparams.items())), handle)
    with open(os.path.join(params_dir, "args.yml"), "w") as handle:
        yaml.safe_dump(dict(sorted(vars(args).items())), handle)
    with open(os.path.join(params_dir, "command.txt"), "w") as handle:
        handle.write(" ".join(getattr(sys, "orig_argv", sys.argv)))


def run_callbacks(
    config: RunConfig, args: argparse.Namespace, run_dir: str, eval_env_kwargs: dict[str, Any]
) -> list[BaseCallback]:
    """The config's callbacks, then checkpoints and evaluation, in rl-zoo3's order."""
    callbacks = make_callbacks(config, run_dir)
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(max(args.save_freq // config.n_envs, 1), run_dir, "rl_model", verbose=1))
    if args.eval_freq > 0:
        eval_env = make_envs(config, args.n_eval_envs, args.seed, eval_env_kwargs, follow_drifts=True)
        follow = any(issubclass(spec.target, DriftSchedule) for spec in config.env_wrappers)
        callbacks.append(
            DriftAwareEval(
                eval_env,
                follow,
                n_eval_episodes=args.eval_episodes,
                eval_freq=max(args.eval_freq // config.n_envs, 1),
                log_path=run_dir,
                best_model_save_path=run_dir,
                deterministic=True,
                verbose=args.verbose,
            )
        )
    return callbacks


def run(args: argparse.Namespace) -> int:
    if args.optimize_hyperparameters:
        from sb3_incrl.zoo import optimize_from_train_args

        return optimize_from_train_args(args)
    try:
        config, eval_env_kwargs = prepare(args)
    except ConfigError as err:
        print(f"sb3-incrl train: error: {err}", file=sys.stderr)
        return 2
    if args.seed < 0:
        args.seed = int(np.random.randint(2**32 - 1, dtype=np.int64))
    env_name = env_folder_name(args.env)
    run_dir = new_run_folder(args.log_folder, env_name)
    save_run_files(os.path.join(run_dir, env_name), config, args)
    env = make_envs(config, config.n_envs, args.seed, config.env_kwargs, run_dir, VEC_ENVS[args.vec_env])
    tensorboard_log = os.path.join(args.tensorboard_log, env_name) if args.tensorboard_log else None
    model = make_model(config, env, args.seed, tensorboard_log, args.verbose)
    callbacks = run_callbacks(config, args, run_dir, eval_env_kwargs)
    learn_kwargs: dict[str, Any] = (
        {} if args.log_interval == -1 else {"log_interval": args.log_interval if args.log_interval > 0 else None}
    )
    if args.verbose:
        print(f"Training {ALGO_NAME} on {config.env_id} for {config.n_timesteps} steps (seed {args.seed}) in {run_dir}")
    try:
        model.learn(config.n_timesteps, callback=callbacks, progress_bar=args.progress, **learn_kwargs)
    except KeyboardInterrupt:  # as rl-zoo3: an interrupted run still saves its model
        pass
    finally:
        model.save(os.path.join(run_dir, env_name))
        env.close()
    if args.verbose:
        print(f"Log path: {run_dir}")
    return 0
