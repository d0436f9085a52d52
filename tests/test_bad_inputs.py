"""Bad inputs at the public boundary, as tables: input -> the error text (or the correct behaviour).

Every row is something a user can do by mistake (or a crafted file can do on purpose) that
used to crash the interpreter, poison the Q-table silently, run code on load or overwrite a
user's file.
"""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import torch as th
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TransformReward
from stable_baselines3 import DQN
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.cli import main
from sb3_incrl.model_file import ModelFileError
from sb3_incrl.validation import check_detector_spaces


class ScriptedEnv(gym.Env):
    """A chain over ``Discrete(n, start=k)`` states; from ``bad_from`` steps on it returns ``obs`` / ``reward``.

    Steps move right (action ``start + 1``) or stay (``start``); the episode ends at the last state
    (reward 1) or after ``length`` steps. Every action it receives must be in its action space.
    """

    def __init__(self, n: int = 4, start: int = 0, action_start: int = 0, obs=None, reward=None,
                 bad_from: int = 3, length: int = 20, terminal_obs=None) -> None:
        self.observation_space = spaces.Discrete(n, start=start)
        self.action_space = spaces.Discrete(2, start=action_start)
        self.obs, self.reward, self.bad_from, self.length, self.terminal_obs = obs, reward, bad_from, length, terminal_obs
        self.actions_seen: list[int] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state, self.t = 0, 0
        return self.observation_space.start, {}

    def step(self, action):
        assert self.action_space.contains(action), f"invalid action {action!r} for {self.action_space}"
        self.actions_seen.append(int(action))
        self.t += 1
        self.state = min(self.state + int(action - self.action_space.start), self.observation_space.n - 1)
        terminated = self.state == self.observation_space.n - 1
        reward = 1.0 if terminated else 0.0
        obs = self.observation_space.start + self.state
        if self.t >= self.bad_from:
            obs = obs if self.obs is None else self.obs
            reward = reward if self.reward is None else self.reward
        if self.terminal_obs is not None and (terminated or self.t >= self.length):
            obs = self.terminal_obs
        return obs, reward, terminated, self.t >= self.length, {}


# ------------------------------------------------------------------ what the env returns, while learning
@pytest.mark.parametrize(("env_kwargs", "error", "message"), [
    ({"obs": 7}, ValueError, r"observation 7 is outside the state range \[0, 4\) of Discrete\(4\)"),
    ({"obs": 10**9}, ValueError, r"observation 1000000000 is outside the state range"),
    ({"obs": -1}, ValueError, r"observation -1 is outside the state range"),
    ({"obs": 2**63 + 5}, (ValueError, OverflowError), r"outside the state range|too large|out of bounds"),
    ({"obs": 1.7}, TypeError, r"observation 1.7 \(float\) is not an integer"),
    ({"obs": np.float64(2.0)}, TypeError, r"observation np.float64\(2.0\) \(float64\) is not an integer"),
    ({"obs": "2"}, TypeError, r"observation '2' \(str\) is not an integer"),
    ({"start": 5, "obs": 2}, ValueError, r"observation 2 is outside the state range \[5, 9\) of Discrete\(4, start=5\)"),
    ({"terminal_obs": 9}, ValueError, r"terminal observation 9 is outside the state range"),
    ({"reward": float("nan")}, ValueError, r"reward nan at step 3 \(env 0: state index \d, action index \d\) is not finite"),
    ({"reward": float("inf")}, ValueError, r"reward inf at step 3 .* is not finite; TabularQ needs finite rewards"),
    ({"reward": -float("inf")}, ValueError, r"reward -inf at step 3"),
])
def test_bad_observations_and_rewards_stop_learn_with_a_message(env_kwargs, error, message) -> None:
    model = TabularQ("TabularPolicy", ScriptedEnv(**env_kwargs), seed=0)
    before = model.q_table.copy()
    with pytest.raises(error, match=message):
        model.learn(200)
    assert np.isfinite(model.q_table).all() and np.abs(model.q_table - before).max() <= 1.0  # nothing poisoned


# ------------------------------------------------------------------ constructor arguments
@pytest.mark.parametrize(("kwargs", "error", "message"), [
    ({"q_init": float("nan")}, ValueError, r"q_init=nan is not finite; allowed: a finite number"),
    ({"q_init": float("inf")}, ValueError, r"q_init=inf is not finite"),
    ({"learning_rate": True}, TypeError, r"learning_rate=True must be a number in \(0.0, 1.0\] or a schedule .* not a bool"),
    ({"learning_rate": "0.1"}, TypeError, r"learning_rate='0.1' must be a number .* not a str"),
    ({"learning_rate": float("nan")}, ValueError, r"learning_rate=nan is not finite"),
    ({"gamma": "0.9"}, TypeError, r"gamma='0.9' must be a finite number in \[0.0, 1.0\], not a str"),
    ({"gamma": True}, TypeError, r"gamma=True must be a finite number .* not a bool"),
    ({"gamma": float("nan")}, ValueError, r"gamma=nan is not finite"),
    ({"exploration_fraction": 1.5}, ValueError, r"exploration_fraction=1.5 is outside the allowed range \[0.0, 1.0\]"),
    ({"exploration_final_temperature": float("inf")}, ValueError, r"exploration_final_temperature=inf is not finite"),
    ({"exploration": 3}, ValueError, r"exploration=3 is unknown; allowed: \['epsilon_greedy', 'softmax'\]"),
    ({"device": "cuda"}, ValueError, r"device='cuda' is not supported"),
])
def test_bad_constructor_arguments_are_refused(kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        TabularQ("TabularPolicy", ScriptedEnv(), **kwargs)


def test_a_wrong_type_is_also_a_value_error() -> None:  # one ``except ValueError`` catches every bad argument
    with pytest.raises(ValueError, match="gamma='0.9'"):
        TabularQ("TabularPolicy", ScriptedEnv(), gamma="0.9")


# ------------------------------------------------------------------ schedules, checked when evaluated
@pytest.mark.parametrize(("schedule", "message"), [
    (lambda progress: float("nan"), r"learning_rate schedule returned nan at progress_remaining=1 \(timestep 1\)"),
    (lambda progress: 5.0, r"returned 5.0 .*; allowed: \(0.0, 1.0\]"),
    (lambda progress: 0.5 if progress > 0.5 else 0.0, r"returned 0.0 at progress_remaining=0.5"),
    (lambda progress: -0.1, r"returned -0.1"),
])
def test_a_learning_rate_schedule_is_checked_when_evaluated(schedule, message) -> None:
    model = TabularQ("TabularPolicy", ScriptedEnv(), learning_rate=schedule, seed=0)
    with pytest.raises(ValueError, match=message):
        model.learn(100)
    assert np.isfinite(model.q_table).all() and np.abs(model.q_table).max() <= 1.0


def test_a_constant_rate_is_read_back_as_the_schedule_would_give_it_and_a_new_schedule_is_asked_again() -> None:
    constant = TabularQ("TabularPolicy", ScriptedEnv(), learning_rate=0.5, seed=3).learn(600)
    called = TabularQ("TabularPolicy", ScriptedEnv(), learning_rate=lambda progress: 0.5, seed=3).learn(600)
    assert np.array_equal(constant.q_table, called.q_table) and constant.q_table.max() > 0.4
    constant.learning_rate = 0.25  # what SB3's load does with custom_objects={"learning_rate": ...}
    constant._setup_lr_schedule()
    assert constant._learning_rate() == 0.25
    constant.lr_schedule = lambda progress: float("nan")  # a schedule set by hand is asked (and checked) again
    with pytest.raises(ValueError, match="returned nan"):
        constant.learn(10, reset_num_timesteps=False)


def test_exploration_fraction_zero_means_the_final_value_at_once() -> None:
    model = TabularQ("TabularPolicy", ScriptedEnv(), exploration_fraction=0.0, exploration_final_eps=0.2, seed=0)
    assert model.exploration_rate == 0.2
    model.learn(50)
    assert model.exploration_rate == 0.2
    soft = TabularQ("TabularPolicy", ScriptedEnv(), exploration="softmax", exploration_fraction=0.0, seed=0).learn(50)
    assert soft.exploration_rate == 1.0  # the final temperature


# ------------------------------------------------------------------ Discrete start offsets
def test_discrete_start_offsets_learn_exactly_what_zero_based_spaces_learn() -> None:
    """Observations minus start into the table, actions plus start out to the env: same numbers, bit for bit."""
    plain = ScriptedEnv(n=5)
    shifted = ScriptedEnv(n=5, start=7, action_start=-3)
    q = [TabularQ("TabularPolicy", env, learning_rate=0.5, seed=4).learn(600) for env in (plain, shifted)]
    assert np.array_equal(q[0].q_table, q[1].q_table) and q[0].q_table[3, 1] > 0.4  # the step into the goal
    assert set(plain.actions_seen) == {0, 1} and set(shifted.actions_seen) == {-3, -2}
    assert len(plain.actions_seen) == len(shifted.actions_seen) == 600
    action, _ = q[1].predict(7 + 3, deterministic=True)
    assert action == q[0].predict(3, deterministic=True)[0] - 3
    actions, _ = q[1].predict(np.array([7, 8, 9]), deterministic=False)
    assert actions.shape == (3,) and set(actions.tolist()) <= {-3, -2}
    forward = q[1].policy(th.tensor([7, 8, 9, 10, 11]))  # the policy called as a torch module: the same offsets
    np.testing.assert_array_equal(forward.numpy(), q[1].predict(np.arange(7, 12), deterministic=True)[0])
    with pytest.raises(ValueError, match=r"observation 12 is outside the state range \[7, 12\)"):
        q[1].policy(th.tensor([12]))


# ------------------------------------------------------------------ predict
@pytest.mark.parametrize(("observation", "error", "message"), [
    (1.7, TypeError, r"observation 1.7 \(float64\) is not an integer: Discrete\(4\) holds the integers \[0, 4\)"),
    (np.array([1.0, 2.0]), TypeError, r"is not an integer"),
    (4, ValueError, r"observation 4 is outside the state range \[0, 4\) of Discrete\(4\)"),
    (-1, ValueError, r"observation -1 is outside the state range"),
    (np.array([0, 10**12]), ValueError, r"observation 1000000000000 is outside"),
    ("2", TypeError, r"observation '2' \(<U1\) is not an integer"),
    (True, TypeError, r"observation True \(bool\) is not an integer"),
])
@pytest.mark.parametrize("deterministic", [True, False])
def test_bad_observations_to_predict_are_refused(observation, error, message, deterministic) -> None:
    model = TabularQ("TabularPolicy", ScriptedEnv(), seed=0)
    with pytest.raises(error, match=message):
        model.predict(observation, deterministic=deterministic)
    with pytest.raises(error, match=message):
        model.policy.predict(observation)


# ------------------------------------------------------------------ detector env of another size
def test_a_detector_env_of_another_size_is_refused_with_a_message() -> None:
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = TabularQ("TabularPolicy", env, seed=0).learn(3_000)
    drifted = TransformReward(gym.make("FrozenLake-v1", is_slippery=False), lambda r: r - 1.0)  # every reward differs
    model.set_env(drifted)
    adapt = IncrementalAdapt.paper(detector_env=gym.make("FrozenLake-v1", map_name="8x8"))
    with pytest.raises(ValueError, match=r"has the observation space Discrete\(64\), but the model's table is built "
                                         r"for Discrete\(16\)"):
        model.learn(200, callback=adapt, reset_num_timesteps=False)


@pytest.mark.parametrize(("detector", "message"), [
    (gym.make("Taxi-v4"), r"observation space Discrete\(500\), but the model's table is built for Discrete\(16\)"),
    (gym.make("CliffWalking-v1"), r"observation space Discrete\(48\)"),
    (ScriptedEnv(n=16), r"the action space Discrete\(2\), but the model's table is built for Discrete\(4\)"),
    (gym.make("CartPole-v1"), r"observation space Box"),
])
def test_detector_spaces_must_match_the_model(detector, message) -> None:
    with pytest.raises(ValueError, match=message):
        check_detector_spaces(detector, spaces.Discrete(16), spaces.Discrete(4))


def test_a_detector_env_with_a_start_offset_is_refused() -> None:
    with pytest.raises(ValueError, match=r"the detector steps envs with 0-based indices"):
        check_detector_spaces(ScriptedEnv(n=4, start=2), spaces.Discrete(4, start=2), spaces.Discrete(2))


# ------------------------------------------------------------------ model files
def _rewrite(source: Path, target: Path, drop: tuple[str, ...] = (), change=None) -> Path:
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for name in old.namelist():
            if name not in drop:
                new.writestr(name, change(name, old.read(name)) if change else old.read(name))
    return target


def _with_data(data_change):
    def change(name: str, content: bytes) -> bytes:
        return json.dumps(data_change(json.loads(content))).encode() if name == "data" else content
    return change


class _WritesMarker:
    """Unpickling this object writes a file (what a crafted model zip could do with any code)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.write_text, (Path(self.path), "code ran on load"))


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("models")
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1"), exploration_final_eps=0.05, seed=0).learn(2_000)
    model.save(folder / "model.zip")
    TabularQ("TabularPolicy", gym.make("FrozenLake-v1", map_name="8x8"), seed=0).save(folder / "big.zip")
    DQN("MlpPolicy", "CartPole-v1", buffer_size=100, learning_starts=10, device="cpu").save(folder / "dqn.zip")
    return folder


def _retag(data: dict, **fields) -> dict:
    """The data with its random stream's array entry changed (``base64=``, ``dtype=``)."""
    return {**data, "_rng": {**data["_rng"], **fields}}


def _malformed(saved: Path, tmp: Path, kind: str) -> Path:
    model = saved / "model.zip"
    big_policy = zipfile.ZipFile(saved / "big.zip").read("policy.pth")
    makers = {
        "dqn": lambda: saved / "dqn.zip",
        "no policy.pth": lambda: _rewrite(model, tmp / "a.zip", drop=("policy.pth",)),
        "no env_model.pth": lambda: _rewrite(model, tmp / "a.zip", drop=("env_model.pth",)),
        "no data": lambda: _rewrite(model, tmp / "a.zip", drop=("data",)),
        "corrupted JSON": lambda: _rewrite(model, tmp / "a.zip", change=lambda n, b: b[:-30] if n == "data" else b),
        "wrong table size": lambda: _rewrite(model, tmp / "a.zip", change=lambda n, b: big_policy if n == "policy.pth" else b),
        "garbage tensors": lambda: _rewrite(model, tmp / "a.zip", change=lambda n, b: b"junk" if n == "env_model.pth" else b),
        "gamma 5": lambda: _rewrite(model, tmp / "a.zip", change=_with_data(lambda d: {**d, "gamma": 5.0})),
        "short array": lambda: _rewrite(model, tmp / "a.zip", change=_with_data(lambda d: _retag(d, base64="AAAA"))),
        "object array": lambda: _rewrite(model, tmp / "a.zip", change=_with_data(lambda d: _retag(d, dtype="|O"))),
        "not a zip": lambda: (tmp / "a.zip").write_text("hello") and tmp / "a.zip",
        "missing": lambda: tmp / "nothing.zip",
    }
    return makers[kind]()


@pytest.mark.parametrize(("kind", "message"), [
    ("dqn", r"is not a TabularQ model: its data has no \['exploration', 'q_init'\] \(its policy class comes from "
            r"stable_baselines3.dqn.policies"),
    ("no policy.pth", r"has no 'policy.pth' entry"),
    ("no env_model.pth", r"has no 'env_model.pth' entry"),
    ("no data", r"has no 'data' entry: it is not a Stable-Baselines3 model zip"),
    ("corrupted JSON", r"its 'data' entry is not valid JSON"),
    ("wrong table size", r"the saved Q-table is torch.float64\[64, 4\], expected torch.float64\[16, 4\]"),
    ("garbage tensors", r"'env_model.pth' is not a readable tensor file"),
    ("gamma 5", r"gamma=5.0 is outside the allowed range \[0.0, 1.0\]"),
    ("short array", r"a data entry is malformed .*an array of shape \(1,\) and dtype uint64 holds 3 bytes"),
    ("object array", r"a data entry is malformed .*an array of dtype object"),
    ("not a zip", r"is not a zip file"),
    ("missing", r"no such model file"),
])
def test_malformed_model_files_give_an_error_naming_the_file(saved, tmp_path, kind, message) -> None:
    path = _malformed(saved, tmp_path, kind)
    with pytest.raises(ModelFileError, match=message) as info:
        TabularQ.load(path)
    assert str(path) in str(info.value)


def test_a_crafted_zip_is_refused_before_anything_is_unpickled(saved, tmp_path) -> None:
    marker = tmp_path / "marker.txt"
    payload = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(cloudpickle.dumps(_WritesMarker(str(marker)))).decode()}
    crafted = _rewrite(saved / "model.zip", tmp_path / "crafted.zip",
                       change=_with_data(lambda d: {**d, "learning_rate": payload}))
    with pytest.raises(ModelFileError, match=r"the data entries \['learning_rate'\] are cloudpickled Python objects, "
                                             r"and unpickling them would run code .* trust=True"):
        TabularQ.load(crafted)
    assert not marker.exists()
    assert main(["enjoy", "--env", "FrozenLake-v1", "--model", str(crafted)]) == 2
    assert not marker.exists()
    TabularQ.load(crafted, trust=True)  # the payload is real: with trust=True SB3's loader runs it
    assert marker.read_text() == "code ran on load"


def test_a_saved_model_holds_json_only_and_loads_back_as_it_was(saved) -> None:
    with zipfile.ZipFile(saved / "model.zip") as archive:
        text = archive.read("data").decode()
    assert ":serialized:" not in text
    json.loads(text)
    model = TabularQ.load(saved / "model.zip")
    assert model.exploration_rate == 0.05  # as saved, so predict(deterministic=False) acts as the saved model did
    assert model.observation_space == spaces.Discrete(16) and model.action_space == spaces.Discrete(4)


@pytest.fixture(scope="module")
def adapted(tmp_path_factory) -> Path:
    """A model saved with the change test's statistics (IncrementalAdapt(test=ChangeTest()) on slippery FrozenLake)."""
    path = tmp_path_factory.mktemp("adapted") / "model.zip"
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1"), seed=0)
    model.learn(1_000, callback=IncrementalAdapt(test="change"))
    model.save(path)
    return path


def _stats(state: dict, name: str, **fields) -> dict:
    stats = state["monitor"]["stats"]
    return {**state, "monitor": {**state["monitor"], "stats": {**stats, name: {**stats[name], **fields}}}}


@pytest.mark.parametrize(("change", "message"), [
    (lambda s: {**s, "detector_rng": [1, 2]}, r"detector_rng=\[1, 2\] is not a uint64 array of shape \(1,\)"),
    # compiled code reads the statistics unchecked: a wrong shape would write outside an array
    (lambda s: _stats(s, "reward_mean", shape=[2, 4, 1], base64=base64.b64encode(bytes(64)).decode()),
     r"change statistic 'reward_mean' is not a float64 array of shape \(16, 4, 4\)"),
    (lambda s: {**s, "monitor": {**s["monitor"], "pending": [[99, 0, 1, 0, 0]]}},
     r"a pending change \(99, 0, 1, 0\) outside a model of \(16, 4\)"),
    (lambda s: {**s, "monitor": {**s["monitor"], "stats": {}}}, r"change statistics with fields \[\]"),
])
def test_a_malformed_adaptation_state_is_refused_when_a_callback_takes_it_up(adapted, tmp_path, change, message) -> None:
    path = _rewrite(adapted, tmp_path / "a.zip",
                    change=_with_data(lambda d: {**d, "adaptation_state": change(d["adaptation_state"])}))
    model = TabularQ.load(path, env=gym.make("FrozenLake-v1"))
    with pytest.raises(ValueError, match=r"the model's adaptation_state cannot be taken up: " + message):
        model.learn(10, callback=IncrementalAdapt(test="change"), reset_num_timesteps=False)


def test_the_change_statistics_are_saved_as_json_and_taken_up_after_a_load(adapted) -> None:
    with zipfile.ZipFile(adapted) as archive:
        text = archive.read("data").decode()
    assert ":serialized:" not in text and '"adaptation_state"' in text
    model = TabularQ.load(adapted, env=gym.make("FrozenLake-v1"))
    saved = model.adaptation_state["monitor"]["stats"]
    assert saved["cycle_count"].shape == (16, 4, 4) and saved["cycle_count"].sum() > 0
    adapt = IncrementalAdapt(test="change")
    model.learn(1, callback=adapt, reset_num_timesteps=False)
    # one step later, the statistics differ from the saved ones at one pair at the most (new ones: at every pair)
    assert (adapt._monitor.stats.cycle_count != saved["cycle_count"]).any(axis=2).sum() <= 1


# ------------------------------------------------------------------ results folders
@pytest.mark.parametrize("command", [["reproduce", "simple-maze"], ["benchmark", "--problems", "simple-maze"]])
def test_a_run_into_a_foreign_folder_is_refused_and_leaves_it_alone(tmp_path, capsys, command) -> None:
    (tmp_path / "summary.json").write_text('{"mine": true}')
    assert main([*command, "--runs", "1", "--episodes", "5", "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert (f"{tmp_path} is not empty (it holds summary.json) and has no config.json of sb3-incrl {command[0]}"
            in err)
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"] and "mine" in (tmp_path / "summary.json").read_text()


def test_a_foreign_config_json_is_refused(tmp_path, capsys) -> None:
    (tmp_path / "config.json").write_text('{"lr": 0.1}')
    assert main(["reproduce", "simple-maze", "--runs", "1", "--episodes", "5", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "config.json was not written by sb3-incrl reproduce" in capsys.readouterr().err


@pytest.mark.slow
def test_a_damaged_run_file_is_named_and_resume_recomputes_it(tmp_path, capsys) -> None:
    argv = ["reproduce", "simple-maze", "--runs", "2", "--episodes", "5", "--exploration", "epsilon_greedy",
            "--jobs", "1", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    damaged = tmp_path / "runs" / "epsilon_greedy" / "run_0001.json"
    good = damaged.read_text()
    damaged.write_text(good[: len(good) // 2])
    capsys.readouterr()
    assert main(argv) == 2
    assert f"file {damaged} is damaged (JSONDecodeError" in capsys.readouterr().err
    assert main([*argv, "--resume"]) == 0
    again, before = json.loads(damaged.read_text()), json.loads(good)
    assert {m: r["steps"] for m, r in again["methods"].items()} == {m: r["steps"] for m, r in before["methods"].items()}
    assert "1 runs computed" in capsys.readouterr().out


def test_ctrl_c_during_an_atomic_write_leaves_no_temporary_file(tmp_path) -> None:
    script = textwrap.dedent(f"""
        import sys
        from sb3_incrl.jsonio import write_json_atomic
        print("ready", flush=True)
        write_json_atomic({str(tmp_path / "big.json")!r}, ["abcdefghij"] * 3_000_000)
    """)
    # a shell's background job ignores SIGINT and its children inherit that (Python then installs no Ctrl-C
    # handler): the child takes SIGINT's default back, as a process started from a terminal has it
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".big.tmp*")) and time.monotonic() < deadline:
        time.sleep(0.005)
    assert list(tmp_path.glob(".big.tmp*")), "the writer never started its temporary file"
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) != 0
    assert os.listdir(tmp_path) == []  # neither a half file nor the temporary one


class _HugeRewards(VecEnvWrapper):
    """A user's VecEnv wrapper returning float64 rewards near the float64 limit (SB3's buffers are float32)."""

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, rewards.astype(np.float64) * 1e308, dones, infos


def test_q_values_overflowing_to_inf_stop_learn_naming_the_step() -> None:
    env = _HugeRewards(DummyVecEnv([lambda: ScriptedEnv(reward=1.0, length=50)]))
    model = TabularQ("TabularPolicy", env, learning_rate=1.0, gamma=1.0, seed=0)
    with pytest.raises(ValueError, match=r"Q\(state index \d, action index \d\) became inf at step \d+ \(env 0, "
                                         r"reward 1e\+308\): the rewards are too large for float64 Q-values"):
        model.learn(300)


def test_a_loaded_model_explores_exactly_as_the_saved_one_would_have(tmp_path) -> None:
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1"), exploration_final_eps=0.3, seed=1).learn(1_500)
    model.save(tmp_path / "model.zip")
    loaded = TabularQ.load(tmp_path / "model.zip")
    observations = np.arange(16).repeat(4)
    ours, theirs = model.predict(observations)[0], loaded.predict(observations)[0]
    assert loaded.exploration_rate == 0.3 and np.array_equal(ours, theirs)  # same rate, same random stream
    assert 0 < np.count_nonzero(ours != model.predict(observations, deterministic=True)[0]) < 40


# ------------------------------------------------------------------ a detector env that lies about its space
class LyingEnv(gym.Wrapper):
    """FrozenLake 4x4 that declares Discrete(16) but, from its 2nd step, returns ``obs`` / ``reward`` instead."""

    def __init__(self, obs, reward) -> None:
        super().__init__(gym.make("FrozenLake-v1", is_slippery=False))
        self.bad_obs, self.bad_reward, self.steps = obs, reward, 0

    def step(self, action):
        s, r, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.steps >= 2:
            s = s if self.bad_obs is None else self.bad_obs
            r = r if self.bad_reward is None else self.bad_reward
        return s, r, terminated, truncated, info


@pytest.fixture(scope="module")
def frozen_lake_model():
    return TabularQ("TabularPolicy", gym.make("FrozenLake-v1", is_slippery=False), seed=0).learn(3_000).env_model.arrays


@pytest.mark.parametrize(("obs", "reward", "message"), [
    (16, None, r"the detector env's observation 16 is not a state of the model \[0, 16\)"),
    (10**9, None, r"observation 1000000000 is not a state"),
    (-1, None, r"observation -1 is not a state"),
    (1.7, None, r"observation 1.7 is not a state"),
    (None, float("nan"), r"returned the reward nan \(not finite\)"),
    (None, float("inf"), r"returned the reward inf \(not finite\)"),
])
def test_a_detector_env_returning_bad_steps_is_refused_before_compiled_code(frozen_lake_model, obs, reward,
                                                                            message) -> None:
    from sb3_incrl.core.detection import detect_drift
    from sb3_incrl.core.local_detection import detect_local
    from sb3_incrl.core.rng import make_rng

    with pytest.raises(ValueError, match=message):
        detect_drift(LyingEnv(obs, reward), frozen_lake_model, 1.0, 10_000, 100, 0.0, make_rng(0), seed=0)
    with pytest.raises(ValueError, match=message):
        # the directed detector walks from the reset state towards the pairs around state 14
        detect_local(LyingEnv(obs, reward), frozen_lake_model, np.array([14]), radius=20, max_steps=10_000, seed=0)
