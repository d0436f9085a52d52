"""The reference agents of ``chandar-lab/LoCA`` (folder ``LoCA_tabular/``), run here by their own code.

The reference is not shipped: ``--reference-code DIR`` names a checkout (the repository or its
``LoCA_tabular`` folder). :func:`run_reference_agent` does what the reference ``main.py`` does for
``method`` 1 (``mb_vi``), 2 (``mb_su``), 4 (``sarsa_lambda``) and 5 (``qlearning``) with
``LoCA_pretraining = True``: its domain and agent settings, ``numpy.random.seed(seed)``, one
``agent.run_train(1_000_000)``, then per run ``agent.run_transition(50_000)`` and
``agent.run_test(100_000, 200)``; the regret of a run is ``200 * 500 - 500 * sum(performance)``
and the standard error the population standard deviation over sqrt(runs), as ``main.py`` computes them.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np


class ReferenceAgent(NamedTuple):
    """A reference agent: its label, module and class, step size and whether it is ``mb_vi``."""

    label: str
    module: str
    cls: str
    alpha: float
    vi: bool = False


#: the reference agents by their ``main.py`` method name (alpha as ``main.py`` sets it)
AGENTS: dict[str, ReferenceAgent] = {
    "qlearning": ReferenceAgent("reference Q-learning (qlearning.py)", "qlearning", "Qlearning_agent", 0.2),
    "sarsa_lambda": ReferenceAgent(
        "reference Sarsa(lambda) (sarsa_lambda.py)", "sarsa_lambda", "SarsaLambda_agent", 0.05
    ),
    "mb_su": ReferenceAgent(
        "reference mb_su: model-based, single update (modelbased.py)", "modelbased", "ModelBased_agent", 0.2
    ),
    "mb_vi": ReferenceAgent(
        "reference mb_vi: model-based, value iteration (modelbased.py)", "modelbased", "ModelBased_agent", 0.2, True
    ),
}


def code_folder(path: str | Path) -> Path:
    """The folder holding the reference's ``domain.py``: ``path`` itself or its ``LoCA_tabular``."""
    path = Path(path)
    for folder in (path, path / "LoCA_tabular"):
        if (folder / "domain.py").is_file() and (folder / "main.py").is_file():
            return folder
    raise FileNotFoundError(
        f"{path} holds no LoCA_tabular/domain.py: give a checkout of chandar-lab/LoCA (or its LoCA_tabular folder)"
    )


def domain_settings() -> dict[str, Any]:
    """``main.py``'s domain settings."""
    return {
        "height": 4,
        "width": 25,
        "stochasticity": 0,
        "gamma": 0.97,
        "init_state_train": -1,
        "init_state_transition": np.array([24]),
        "init_state_test": -1,
        "init_state_eval": np.arange(10, 15),
        "init_state_nopretrain": -1,
        "state_space_multiplier": 1,
    }


def agent_settings(agent: ReferenceAgent) -> dict[str, Any]:
    """``main.py``'s agent settings for ``agent``."""
    return {
        "alpha": agent.alpha,
        "lambda": 0.95,
        "nstep_model": 1,
        "max_episode_length": 100,
        "epsilon": 0.1,
        "transition_epsilon": 0.1,
        "q_init": 4,
        "model_iterations": 5,
        "eval_episodes": 10,
        "eval_epsilon": 0,
        "eval_max_steps": 40,
        "vi": agent.vi,
    }


def _reference_classes(folder: Path, agent: ReferenceAgent) -> tuple[Any, Any]:
    """The reference's ``Domain`` and the agent's class, imported from ``folder``."""
    sys.path.insert(0, str(folder))
    try:
        domain = importlib.import_module("domain")
        module = importlib.import_module(agent.module)
    finally:
        sys.path.remove(str(folder))
    if not str(getattr(domain, "__file__", "")).startswith(str(folder)):
        raise ImportError(f"'domain' was imported from {domain.__file__}, not from {folder}")
    return domain.Domain, getattr(module, agent.cls)


def reference_standard_error(values: Any) -> float:
    """``main.py``'s standard error: the population standard deviation over sqrt(runs)."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.std() / math.sqrt(values.size))


def run_reference_agent(
    code: str | Path, name: str, runs: int, seed: int = 0, steps: tuple[int, int, int] = (1_000_000, 50_000, 100_000)
) -> dict[str, Any]:
    """The reference agent ``name`` (a key of :data:`AGENTS`) through ``main.py``'s LoCA protocol, timed.

    Returns its label, the runs, every run's regret and phase-3 curve (evaluations every 500 steps), the
    mean curve, the regret's mean and standard error, and the wall and CPU seconds (pre-training apart).
    The reference prints policies as it goes; that output is dropped.
    """
    agent = AGENTS[name]
    folder = code_folder(code)
    domain_cls, agent_cls = _reference_classes(folder, agent)
    window = 500
    datapoints = steps[2] // window
    started, cpu = time.perf_counter(), time.process_time()
    np.random.seed(seed)  # the reference draws from numpy's global generator
    performance = np.zeros((runs, datapoints))
    with contextlib.redirect_stdout(io.StringIO()):
        learner = agent_cls(agent_settings(agent), domain_cls(domain_settings()))
        learner.run_train(steps[0])
        pretrain_seconds = time.perf_counter() - started
        for run in range(runs):
            learner.run_transition(steps[1])
            performance[run] = learner.run_test(steps[2], datapoints)
    regrets = datapoints * window - performance.sum(axis=1) * window
    return {
        "method": name,
        "label": agent.label,
        "n": runs,
        "seed": seed,
        "steps": list(steps),
        "regret": float(regrets.mean()),
        "regret_se": reference_standard_error(regrets),
        "regrets": [float(r) for r in regrets],
        "curve": [float(v) for v in performance.mean(axis=0)],
        "performance": performance.tolist(),
        "seconds": time.perf_counter() - started,
        "cpu_seconds": time.process_time() - cpu,
        "pretrain_seconds": pretrain_seconds,
    }
