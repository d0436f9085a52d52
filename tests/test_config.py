"""Config safety: every error names the key, the file and what is allowed, before any training."""

from __future__ import annotations

import os
import pathlib

import pytest
import yaml
from stable_baselines3.common.utils import LinearSchedule

from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.cli import main
from sb3_incrl.config import ConfigError, load_config, load_yaml, parse_key_values, validate_section
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.train import DEFAULT_CONFIG, check_buildable

ENV = "sb3_incrl/SimpleMaze-v0"
GOOD = {
    "policy": "TabularPolicy",
    "n_timesteps": 1000,
    "learning_rate": 0.1,
    "env_wrapper": [{"sb3_incrl.envs.drift.DriftSchedule": {"drifts": [{"at_timestep": 500, "kind": "add_obstacle", "cell": [7, 4]}]}}],
    "callback": [{"sb3_incrl.callbacks.IncrementalAdapt": {"update": {"neighbourhood": {"m": 3}}}}],
}


def write(tmp_path: pathlib.Path, section: dict, env_id: str = ENV) -> str:
    path = tmp_path / "conf.yml"
    path.write_text(yaml.safe_dump({env_id: section}))
    return str(path)


def train_error(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture, conf: str, *extra: str) -> str:
    """Run ``sb3-incrl train``; it must exit 2 and leave the log folder without any run."""
    logs = tmp_path / "logs"
    status = main(["train", "--env", ENV, "-conf", conf, "-f", str(logs), "--seed", "0", *extra])
    assert status == 2
    assert not logs.exists() or not any(logs.rglob("*.zip")) and not any(logs.rglob("config.yml"))
    return capsys.readouterr().err


def test_good_section_resolves_classes_and_schedule(tmp_path: pathlib.Path) -> None:
    config = load_config(write(tmp_path, {**GOOD, "learning_rate": "lin_0.5"}), ENV)
    assert config.n_timesteps == 1000 and config.n_envs == 1
    assert config.env_wrappers[0].target is DriftSchedule and config.callbacks[0].target is IncrementalAdapt
    schedule = config.algorithm_kwargs["learning_rate"]
    assert isinstance(schedule, LinearSchedule)
    assert (schedule(1.0), schedule(0.5), schedule(0.0)) == (0.5, 0.25, 0.0)


def test_every_shipped_section_validates_and_builds() -> None:
    sections = load_yaml(DEFAULT_CONFIG)
    assert {"sb3_incrl/Maze-v0", "sb3_incrl/SimpleMaze-v0"} <= set(sections)
    for env_id in sections:
        config = load_config(DEFAULT_CONFIG, env_id)
        check_buildable(config, config.env_kwargs)
        assert config.callbacks and config.env_wrappers, f"{env_id} has no drift or no IncrementalAdapt"


def test_unknown_key_names_key_file_and_allowed(tmp_path, capsys) -> None:
    conf = write(tmp_path, {**GOOD, "exploration_finale_eps": 0.1})
    err = train_error(tmp_path, capsys, conf)
    assert "unknown key 'exploration_finale_eps'" in err and conf in err and ENV in err
    assert "did you mean 'exploration_final_eps'" in err and "'gamma'" in err


def test_wrong_type(tmp_path, capsys) -> None:
    conf = write(tmp_path, {**GOOD, "gamma": "high"})
    err = train_error(tmp_path, capsys, conf)
    assert "gamma='high' has the wrong type; allowed: a number" in err and conf in err


@pytest.mark.parametrize(("key", "value", "message"), [
    ("n_timesteps", -5, "n_timesteps=-5 has the wrong type or value; allowed: a positive integer"),
    ("n_envs", 1.5, "n_envs=1.5 has the wrong type or value; allowed: an integer >= 1"),
    ("learning_rate", "lin_x", "'lin_x' is not lin_X with X a number"),
    ("learning_rate", "lin_2", "'lin_2': the initial learning rate X must be in (0, 1]"),
    ("learning_rate", "exp_0.1", "learning_rate='exp_0.1'; allowed: a number in (0, 1] or lin_X"),
    ("learning_rate", 1.5, "learning_rate=1.5 is outside the allowed range (0.0, 1.0]"),
    ("exploration", "greedy", "exploration='greedy' is unknown; allowed: ['epsilon_greedy', 'softmax']"),
    ("policy", "MlpPolicy", "policy='MlpPolicy'; allowed: ['TabularPolicy'] or a dotted path"),
    ("policy_kwargs", "dict(a=1)", "must be a mapping (strings are not evaluated as Python)"),
    ("env_kwargs", {"layout_file": "nope"}, "layout_file 'nope' is neither a file nor a packaged layout"),
    ("env_kwargs", {"colour": "red"}, "env_kwargs={'colour': 'red'}"),
    ("seed", 3, "key 'seed' is set by the command line --seed"),
    ("normalize", True, "normalize=True cannot apply: VecNormalize needs Box observations"),
    ("frame_stack", 4, "frame_stack=4 cannot apply: frame stacking needs Box observations"),
    ("env_wrapper", "os.system", "'os.system' is not a subclass of gymnasium.core.Wrapper"),
    ("env_wrapper", "no_such_module.Wrapper", "cannot import module 'no_such_module'"),
    ("env_wrapper", "DriftSchedule", "'DriftSchedule' must be a dotted import path"),
    ("callback", "stable_baselines3.common.callbacks.Nope", "module 'stable_baselines3.common.callbacks' has no attribute 'Nope'"),
    ("callback", "sb3_incrl.envs.drift.DriftSchedule", "is not a subclass of stable_baselines3.common.callbacks.BaseCallback"),
    ("callback", [{"sb3_incrl.callbacks.IncrementalAdapt": {"update": {"neighbourhood": {"m": -1}}}}],
     "m=-1 must be an integer >= 0"),
    ("env_wrapper", [{"sb3_incrl.envs.drift.DriftSchedule": {"drifts": [{"at_episode": 1, "kind": "teleport"}]}}],
     "unknown kind 'teleport'; this env allows ['add_obstacle'"),
])
def test_bad_values(tmp_path, capsys, key, value, message) -> None:
    conf = write(tmp_path, {**GOOD, key: value})
    err = train_error(tmp_path, capsys, conf)
    assert message in err, err
    assert conf in err


def test_missing_section_and_unregistered_env(tmp_path, capsys) -> None:
    conf = write(tmp_path, GOOD, env_id="sb3_incrl/Maze-v0")
    err = train_error(tmp_path, capsys, conf)
    assert f"{conf}: no section for env id {ENV!r}" in err and "['sb3_incrl/Maze-v0']" in err
    status = main(["train", "--env", "sb3_incrl/Maze-v9", "-conf", conf, "-f", str(tmp_path / "logs")])
    assert status == 2
    assert "env id 'sb3_incrl/Maze-v9' is not registered" in capsys.readouterr().err


def test_required_keys(tmp_path) -> None:
    for key in ("policy", "n_timesteps"):
        with pytest.raises(ConfigError, match=f"the key '{key}' is required"):
            validate_section({k: v for k, v in GOOD.items() if k != key}, ENV, "conf.yml")


def test_safe_loader_refuses_python_tags(tmp_path, capsys) -> None:
    path = tmp_path / "evil.yml"
    path.write_text(f"{ENV}:\n  policy: !!python/object/apply:os.system ['touch {tmp_path}/pwned']\n  n_timesteps: 10\n")
    err = train_error(tmp_path, capsys, str(path))
    assert f"{path}: not a valid safe YAML file (Python tags are refused)" in err
    assert not (tmp_path / "pwned").exists()


def test_params_errors_point_to_params(tmp_path, capsys) -> None:
    conf = write(tmp_path, GOOD)
    err = train_error(tmp_path, capsys, conf, "-params", "gama:0.9")
    assert err.startswith("sb3-incrl train: error: -params: unknown key 'gama' (did you mean 'gamma'?)")
    err = train_error(tmp_path, capsys, conf, "-params", "learning_rate:2")
    assert err.startswith("sb3-incrl train: error: -params: learning_rate=2.0 is outside the allowed range")
    err = train_error(tmp_path, capsys, conf, "-params", "gamma")
    assert "-params: 'gamma' is not key:value" in err
    assert parse_key_values(["learning_rate:lin_0.1", "env_kwargs:{step_reward: -1}", "exploration:softmax"], "-params") == {
        "learning_rate": "lin_0.1", "env_kwargs": {"step_reward": -1}, "exploration": "softmax"}


def test_missing_config_file(tmp_path, capsys) -> None:
    err = train_error(tmp_path, capsys, str(tmp_path / "absent.yml"))
    assert f"cannot read the config file {str(tmp_path / 'absent.yml')!r}" in err


def test_nothing_written_is_overwritten(tmp_path) -> None:
    """A new run never reuses a folder: it takes the next number, as rl-zoo3 does."""
    from sb3_incrl.train import new_run_folder

    logs = tmp_path / "logs"
    first = new_run_folder(str(logs), "Env")
    (pathlib.Path(first) / "keep.txt").write_text("x")
    os.makedirs(logs / "tabular_q" / "Env_7")
    assert new_run_folder(str(logs), "Env") == str(logs / "tabular_q" / "Env_8")
    assert (pathlib.Path(first) / "keep.txt").read_text() == "x"
