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
  ``--eval-env-kwargs`` unless ``--env-kwargs`` or ``--eval-env-kwargs`` is given.

Needs the ``zoo`` extra (``pip install sb3-incrl[zoo]``).
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Sequence
from typing import Any

import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.config import ALGO_NAME, ConfigError, load_config, require_env, split_env_id
from sb3_incrl.train import DEFAULT_CONFIG, check_buildable

USAGE = "usage: python -m sb3_incrl.zoo train --algo tabular_q --env ENV_ID [rl-zoo3 train options]"


def register_algorithm() -> None:
    """Put TabularQ in rl-zoo3's algorithm table under ``tabular_q`` (idempotent)."""
    from rl_zoo3.utils import ALGOS

    ALGOS.setdefault(ALGO_NAME, TabularQ)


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
        raise ConfigError(f"--algo {known.algo!r}: this launcher trains {ALGO_NAME!r}; use rl_zoo3 itself for the others")
    if known.optimize_hyperparameters:
        raise ConfigError(f"-optimize: rl-zoo3 has no hyperparameter sampler for {ALGO_NAME!r}")
    module, _ = split_env_id(known.env)
    env_id = require_env(known.env)
    conf = known.conf_file or DEFAULT_CONFIG
    config = load_config(conf, env_id, literal_overrides(known.hyperparams))
    if known.env_kwargs:  # rl-zoo3 lets --env-kwargs replace the section's env_kwargs
        config.env_kwargs = literal_overrides(known.env_kwargs)
    check_buildable(config, literal_overrides(known.eval_env_kwargs) if known.eval_env_kwargs else config.env_kwargs)
    packages = [*known.gym_packages, "sb3_incrl", *([module] if module else [])]
    args += ["--env", env_id, "-conf", conf, "--gym-packages", *dict.fromkeys(packages)]
    for flag, values in (("--env-kwargs", known.env_kwargs), ("--eval-env-kwargs", known.eval_env_kwargs),
                         ("-params", known.hyperparams)):
        if values:
            args += [flag, *values]
    if known.env_kwargs is None and known.eval_env_kwargs is None and config.env_kwargs:
        args += ["--eval-env-kwargs", *(f"{key}:{value!r}" for key, value in config.env_kwargs.items())]
    return args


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
