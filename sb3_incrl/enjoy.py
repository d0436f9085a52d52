"""``sb3-incrl enjoy``: load a trained TabularQ model and show or save its greedy path.

The model is found as rl-zoo3's ``enjoy.py`` finds it (``-f LOGDIR --env ENV --exp-id k``,
``--load-best``, ``--load-checkpoint N``, ``--load-last-checkpoint``) or given by ``--model``,
and loaded without unpickling anything (``--trust`` allows an older, pickled file).
The env is rebuilt from the run's ``config.yml`` (``env_kwargs`` and wrappers) in the layout
the model was trained in last: every scheduled drift applied (``--no-drifts``: the original).

Output: the path drawn on the map as text (``*`` marks the cells walked; envs without a map
print their ansi frames), ``--output FILE.png`` (a picture of the path, for envs with
``render_image``) or ``--output FILE.gif`` (one rgb_array frame per step).
"""

from __future__ import annotations

import argparse
import glob
import inspect
import os
import sys
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.config import (
    ALGO_NAME,
    ConfigError,
    ObjectSpec,
    env_folder_name,
    instantiate,
    load_yaml,
    parse_key_values,
    require_env,
    validate_section,
)
from sb3_incrl.envs.drift import TRIGGERS, DriftSchedule
from sb3_incrl.model_file import TRUST_HINT, ModelFileError
from sb3_incrl.train import latest_run_id

OUTPUT_FORMATS = (".png", ".gif")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--algo", default=ALGO_NAME, choices=[ALGO_NAME], help="RL algorithm")
    parser.add_argument("--env", required=True, help="environment id (EnvId or module:EnvId)")
    parser.add_argument("-f", "--folder", default="logs", help="log folder of the runs")
    parser.add_argument("--exp-id", type=int, default=0, help="run number k of ENV_k (0: the latest)")
    parser.add_argument("--model", default=None, help="path of a model zip (instead of -f/--exp-id)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--load-best", action="store_true", help="load best_model.zip (from evaluation)")
    which.add_argument("--load-checkpoint", type=int, metavar="N", help="load rl_model_N_steps.zip")
    which.add_argument("--load-last-checkpoint", action="store_true", help="load the last checkpoint")
    parser.add_argument("-n", "--n-timesteps", type=int, default=1000, help="longest path walked")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env reset")
    parser.add_argument(
        "--env-kwargs", nargs="+", metavar="KEY:VALUE", help="replace the run's env_kwargs (YAML values)"
    )
    parser.add_argument("--no-drifts", action="store_true", help="show the original layout, before any drift")
    parser.add_argument("--output", default=None, help="save the path as FILE.png or FILE.gif instead of printing it")
    parser.add_argument(
        "--trust",
        action="store_true",
        help="allow a model file whose data needs unpickling (runs code from the file: trusted files only)",
    )


@dataclass
class Walk:
    """The greedy path: states visited, frames rendered (gif), return, and how it ended."""

    states: list[int]
    frames: list[Any]
    total_reward: float
    terminated: bool


def model_path(args: argparse.Namespace, env_name: str) -> tuple[str, str | None]:
    """(model zip, run folder or None), by rl-zoo3's get_model_path rules."""
    if args.model is not None:
        if not os.path.isfile(args.model):
            raise ConfigError(f"--model {args.model!r}: no such file")
        return args.model, os.path.dirname(os.path.abspath(args.model))
    algo_dir = os.path.join(args.folder, args.algo)
    exp_id = args.exp_id or latest_run_id(algo_dir, env_name)
    run_dir = os.path.join(algo_dir, f"{env_name}_{exp_id}")
    if exp_id <= 0 or not os.path.isdir(run_dir):
        raise ConfigError(
            f"no run folder {run_dir!r} (runs are LOGDIR/{args.algo}/{env_name}_k; check -f, --env and --exp-id)"
        )
    if args.load_best:
        path = os.path.join(run_dir, "best_model.zip")
    elif args.load_checkpoint is not None:
        path = os.path.join(run_dir, f"rl_model_{args.load_checkpoint}_steps.zip")
    elif args.load_last_checkpoint:
        checkpoints = glob.glob(os.path.join(run_dir, "rl_model_*_steps.zip"))
        if not checkpoints:
            raise ConfigError(f"no checkpoint rl_model_*_steps.zip in {run_dir!r} (train with --save-freq)")
        path = max(checkpoints, key=lambda p: int(p.rsplit("_", 2)[-2]))
    else:
        path = os.path.join(run_dir, f"{env_name}.zip")
    if not os.path.isfile(path):
        raise ConfigError(f"no model {path!r} in the run folder")
    return path, run_dir


def run_section(run_dir: str | None, env_name: str) -> tuple[dict[str, Any], str]:
    """(hyperparameters the run saved in ENV/config.yml, rl-zoo3's or ours, or {}; their file)."""
    path = "" if run_dir is None else os.path.join(run_dir, env_name, "config.yml")
    if not os.path.isfile(path):
        return {}, "(no config.yml)"
    section = load_yaml(path)
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: expected a mapping of hyperparameters")
    return section, path


def drifts_now(spec: ObjectSpec) -> ObjectSpec:
    """The DriftSchedule spec with every drift due at the first reset: the final layout."""
    drifts = [
        {**{k: v for k, v in d.items() if k not in TRIGGERS}, "at_episode": 0} for d in spec.kwargs.get("drifts", [])
    ]
    return ObjectSpec(spec.path, {**spec.kwargs, "drifts": drifts}, spec.target)


def make_env(env_id: str, section: dict[str, Any], render_mode: str | None, source: str, apply_drifts: bool) -> gym.Env:
    """The run's env and wrappers, drifts applied at reset (or left out)."""
    config = validate_section({"policy": "TabularPolicy", "n_timesteps": 1, **section}, env_id, source)
    try:
        env = gym.make(env_id, render_mode=render_mode, **config.env_kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: env_kwargs={config.env_kwargs!r} for {env_id}: {err}") from err
    for spec in config.env_wrappers:
        if issubclass(spec.target, DriftSchedule):
            if not apply_drifts:
                continue
            spec = drifts_now(spec)
        env = instantiate(spec, f"{source}: env_wrapper", env)
    return env


def walk_greedy(model: TabularQ, env: gym.Env, max_steps: int, seed: int, with_frames: bool) -> Walk:
    """Follow argmax Q from the reset state until the episode ends or max_steps."""
    obs, _ = env.reset(seed=seed)
    states, frames = [int(obs)], [env.render()] if with_frames else []
    total, terminated = 0.0, False
    for _ in range(max_steps):
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(int(action))
        states.append(int(obs))
        total += float(reward)
        if with_frames:
            frames.append(env.render())
        if terminated or truncated:
            break
    return Walk(states, frames, total, bool(terminated))


def path_on_map(env: gym.Env, states: list[int]) -> str:
    """The env's ASCII layout with '*' on every cell walked (start and goal keep their letter)."""
    unwrapped: Any = env.unwrapped  # a world of ours (GridMaze, Warehouse), with a layout and cells
    rows = [list(line) for line in unwrapped.layout.splitlines()]
    for state in states:
        row, col = unwrapped.state_to_cell(state)
        if rows[row][col] == ".":
            rows[row][col] = "*"
    return "\n".join("".join(row) for row in rows)


def path_image(unwrapped: Any, states: list[int]) -> Any:
    """``render_image`` of the path: GridMaze takes ``path``, Warehouse ``routes`` per robot."""
    parameters = inspect.signature(unwrapped.render_image).parameters
    if "path" in parameters:
        return unwrapped.render_image(path=states)
    return unwrapped.render_image(routes={getattr(unwrapped, "robot", 0): states})


def save_output(path: str, env: gym.Env, walk: Walk) -> None:
    """PNG: the path drawn by render_image; GIF: the frames, 8 per second."""
    from PIL import Image

    if path.lower().endswith(".png"):
        Image.fromarray(path_image(env.unwrapped, walk.states)).save(path)
    else:
        images = [Image.fromarray(frame) for frame in walk.frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=125, loop=0)


def output_render_mode(output: str | None) -> tuple[str | None, bool]:
    """(render_mode, frames needed) for the chosen output; a wrong format fails before loading."""
    if output is None:
        return None, False
    suffix = os.path.splitext(output)[1].lower()
    if suffix not in OUTPUT_FORMATS:
        raise ConfigError(f"--output {output!r}: unknown format {suffix!r}; allowed: {list(OUTPUT_FORMATS)}")
    return (None, False) if suffix == ".png" else ("rgb_array", True)


def run(args: argparse.Namespace) -> int:
    try:
        env_id = require_env(args.env)
        env_name = env_folder_name(args.env)
        render_mode, with_frames = output_render_mode(args.output)
        path, run_dir = model_path(args, env_name)
        section, source = run_section(run_dir, env_name)
        if args.env_kwargs is not None:
            section["env_kwargs"] = parse_key_values(args.env_kwargs, "--env-kwargs")
        env = make_env(env_id, section, render_mode, source, not args.no_drifts)
        if args.output is None and not hasattr(env.unwrapped, "layout"):  # no map: print ansi frames
            render_mode, with_frames = "ansi", True
            env = make_env(env_id, section, render_mode, source, not args.no_drifts)
        if args.output and args.output.lower().endswith(".png") and not hasattr(env.unwrapped, "render_image"):
            raise ConfigError(f"--output {args.output!r}: {env_id} has no render_image(path) to draw a PNG; use a .gif")
        model = TabularQ.load(path, trust=args.trust)
        if model.observation_space != env.observation_space or model.action_space != env.action_space:
            raise ConfigError(
                f"{path} was trained on {model.observation_space} x {model.action_space}, but {env_id} has "
                f"{env.observation_space} x {env.action_space}; check --env"
            )
    except ModelFileError as err:
        hint = " (on this command line: --trust)" if TRUST_HINT in str(err) else ""
        print(f"sb3-incrl enjoy: error: {err}{hint}", file=sys.stderr)
        return 2
    except ConfigError as err:
        print(f"sb3-incrl enjoy: error: {err}", file=sys.stderr)
        return 2
    walk = walk_greedy(model, env, args.n_timesteps, args.seed, with_frames)
    ending = "reached a terminal state" if walk.terminated else "did not end"
    print(f"{path}: greedy path of {len(walk.states) - 1} steps, return {walk.total_reward:g}, {ending}")
    if args.output is not None:
        save_output(args.output, env, walk)
        print(f"saved {args.output}")
    elif with_frames:
        print("\n".join(str(frame) for frame in walk.frames))
    else:
        print(path_on_map(env, walk.states))
    env.close()
    return 0
