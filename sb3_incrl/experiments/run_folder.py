"""The run driver of ``sb3-incrl reproduce`` and ``sb3-incrl benchmark``: a results folder that resumes.

A command describes its work as stages of independent tasks, each task computing one record
saved to its own JSON file under ``--out`` (with a ``config.json`` beside them, so that the
same command resumes and a different one is refused before anything is overwritten).
:func:`drive` then

1. refuses a folder holding something else, and one another run is using (:mod:`.folder_lock`);
2. writes ``config.json``, removes the temporary files of writers killed before their rename;
3. computes the tasks whose file is missing (with ``--resume``: or does not read back), spread
   over ``--jobs`` processes or a Ray cluster, saving each record atomically as it comes;
4. reads every record back, validated (a damaged file is named, never used), and hands them to
   the command, which writes its summary from them: a resumed run's summary is therefore the
   same, byte for byte, as an uninterrupted one's. ``timing.json`` holds what differs (the
   wall time, how many tasks were computed and how many resumed).

Every refusal and fault (a lock held, a damaged file, a full disk, a worker killed) ends the
command with status 2 and one line naming the folder or file; finished records stay.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

from tqdm import tqdm

from sb3_incrl.experiments.dispatch import WorkerDied, run_tasks
from sb3_incrl.experiments.folder_lock import LOCK_NAME, FolderLocked, describe, folder_lock
from sb3_incrl.jsonio import TEMPORARY_MARK, jsonable, remove_temporaries, write_json_atomic


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def jobs(text: str) -> int:
    """argparse type: a number of processes >= 1, or -1 for all cores."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(
            f"{value} is not allowed: give a number of processes >= 1, or -1 for all cores"
        )
    return value


def name_list(
    allowed: Sequence[str], what: str, all_means_each_kinds: bool = False
) -> Callable[[str], list[str] | None]:
    """An argparse type: a comma-separated list of names from ``allowed`` (or ``all``; with
    ``all_means_each_kinds``, ``all`` is None: every name each problem's kind has)."""

    def parse(text: str) -> list[str] | None:
        if text == "all" and all_means_each_kinds:
            return None
        names = list(allowed) if text == "all" else [n.strip() for n in text.split(",") if n.strip()]
        unknown = [n for n in names if n not in allowed]
        if unknown or not names:
            why = f"unknown {what} {unknown[0]!r}" if unknown else f"no {what} given"
            raise argparse.ArgumentTypeError(f"{why}; allowed: all, or a comma-separated list of {', '.join(allowed)}")
        return list(dict.fromkeys(names))

    return parse


def out_dir(text: str) -> Path:
    """argparse type: a folder that is new or exists (not a file)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory; give a new or an existing folder")
    return path


def _ours_in_passing(name: str) -> bool:
    """The lock and the temporary files of a run of ours starting in the folder (not a foreign file)."""
    return name == LOCK_NAME or (name.startswith(".") and TEMPORARY_MARK in name)


def check_resumable(out: Path, config: dict[str, Any], command: str) -> str | None:
    """Why ``out`` cannot hold this run of ``command`` (e.g. ``"sb3-incrl benchmark"``), or None (a new
    folder, or one holding the same configuration: it resumes)."""
    path = out / "config.json"
    if not path.is_file():
        present = sorted(p for p in out.iterdir() if not _ours_in_passing(p.name)) if out.is_dir() else []
        if present:
            return (
                f"{out} is not empty (it holds {present[0].name}) and has no config.json of {command}: "
                "its files were not written by this project and would be overwritten; use another --out"
            )
        return None
    try:
        with open(path) as handle:
            saved = json.load(handle)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"{path} is unreadable ({err}); use another --out"
    if not isinstance(saved, dict) or "format" not in saved:
        return f"{path} was not written by {command} (no 'format' key); use another --out"
    if saved != config:
        changed = sorted(k for k in config if saved.get(k) != config[k])
        return (
            f"{out} holds a different experiment (differs in: {', '.join(changed)}); "
            "run with the same arguments to resume, or use another --out"
        )
    return None


class DamagedFile(ValueError):
    """A record's file that cannot be read back (edited, truncated, another record's); the message names it."""


def read_record(path: Path, keys: Sequence[str], expect: Mapping[str, Any]) -> dict[str, Any]:
    """The record in ``path``: a JSON object holding ``keys``, whose items ``expect`` has are equal to
    them (the record is the one its name says); :class:`DamagedFile` otherwise."""
    try:
        with open(path) as handle:
            record = json.load(handle)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DamagedFile(f"file {path} is damaged ({type(err).__name__}: {err})") from None
    if not isinstance(record, dict):
        raise DamagedFile(f"file {path} is damaged (it holds a {type(record).__name__}, not a record)")
    missing = [key for key in (*keys, *expect) if key not in record]
    if missing:
        raise DamagedFile(f"file {path} is damaged (it lacks {missing})")
    wrong = {key: record[key] for key, value in expect.items() if record[key] != value}
    if wrong:
        raise DamagedFile(f"file {path} is damaged (it holds the record of {wrong}, not of {dict(expect)})")
    return record


class Task(NamedTuple):
    """One record to compute: its file, the arguments of the stage's function, what the record must say."""

    path: Path
    args: tuple[Any, ...]
    expect: Mapping[str, Any]


class Stage(NamedTuple):
    """Independent tasks of one function, e.g. every run of a matrix; ``name`` counts them in ``timing.json``."""

    name: str
    fn: Callable[..., Mapping[str, Any]]
    tasks: Sequence[Task]
    keys: Sequence[str]  # what every record holds (a file without them is damaged)
    progress: str | None = None  # the progress bar's title; None: no bar


class Options(NamedTuple):
    """How to compute: ``--jobs``, ``--backend``, ``--resume`` (re-read every finished file), the progress bar."""

    jobs: int
    backend: str
    resume: bool
    progress: bool

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Options:
        return cls(args.jobs, args.backend, args.resume, not args.no_progress)


class Done(NamedTuple):
    """What :func:`drive` hands to the command: every stage's records (in task order) and the counts."""

    records: dict[str, list[dict[str, Any]]]
    computed: dict[str, int]
    resumed: dict[str, int]
    seconds: float


class Refused(RuntimeError):
    """The folder cannot hold this run (another experiment, foreign files, a missing backend)."""


def _is_finished(task: Task, stage: Stage, check: bool) -> bool:
    """Whether a task's file exists (and, with ``check``, reads back as its record)."""
    if not task.path.is_file():
        return False
    if not check:
        return True
    try:
        read_record(task.path, stage.keys, task.expect)
    except DamagedFile:
        return False
    return True


def _keyed(fn: Callable[..., Mapping[str, Any]], path: Path, *args: Any) -> tuple[Path, Mapping[str, Any]]:
    """``fn(*args)`` with the file it goes to (a task of ``run_tasks``: records come back in any order)."""
    return path, fn(*args)


def compute_stage(stage: Stage, options: Options) -> int:
    """Compute and save the stage's unfinished tasks; returns how many were computed."""
    todo = [t for t in stage.tasks if not _is_finished(t, stage, options.resume)]
    bar = tqdm(
        total=len(stage.tasks),
        initial=len(stage.tasks) - len(todo),
        unit="run",
        desc=stage.progress,
        disable=stage.progress is None or not options.progress,
        file=sys.stderr,
    )
    with bar:
        work = [(stage.fn, t.path, *t.args) for t in todo]
        for path, record in run_tasks(_keyed, work, options.jobs, options.backend):
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, jsonable(record), indent=None)  # ~6 bytes a number: runs hold every episode
            bar.update()
    return len(todo)


def _why_refused(out: Path, config: dict[str, Any], command: str, backend: str) -> str | None:
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        return "--backend ray needs Ray: pip install 'sb3-incrl[ray]'"
    return check_resumable(out, config, command)


@contextmanager
def _holding(command: str, out: Path, config: dict[str, Any], backend: str) -> Iterator[None]:
    """Steps 1 and 2: refuse a folder that cannot hold this run, lock it, write ``config.json``, clear
    the temporary files of killed writers; the folder stays locked while the block runs."""
    why = _why_refused(out, config, command, backend)
    if why and not (out / LOCK_NAME).is_file():  # with a lock there, its owner may be writing: the lock decides
        raise Refused(why)
    with folder_lock(out, command) as stale:
        if stale is not None:
            print(
                f"{command}: note: took over the lock of {describe(stale)}, which ended without releasing it",
                file=sys.stderr,
            )
        why = _why_refused(out, config, command, backend)  # again: another run may have begun it meanwhile
        if why:
            raise Refused(why)
        write_json_atomic(out / "config.json", config)
        remove_temporaries(out)
        yield


def _compute(stages: Sequence[Stage], options: Options) -> Done:
    """Steps 3 and 4: every stage's missing records computed and saved, then all of them read back."""
    started = time.perf_counter()
    computed = {stage.name: compute_stage(stage, options) for stage in stages}
    records = {s.name: [read_record(t.path, s.keys, t.expect) for t in s.tasks] for s in stages}
    resumed = {s.name: len(s.tasks) - computed[s.name] for s in stages}
    return Done(records, computed, resumed, time.perf_counter() - started)


def drive(
    command: str,
    out: Path,
    config: dict[str, Any],
    stages: Sequence[Stage],
    options: Options,
    finish: Callable[[Done], int],
) -> int:
    """Run ``command``'s stages in ``out`` (see the module's docstring), then ``finish(done)`` (still
    holding the folder), which writes the command's outputs from the records; returns the exit
    status: 2 with one line of error on any refusal or fault."""
    try:
        with _holding(command, out, config, options.backend):
            done = _compute(stages, options)
            timing = {"seconds": done.seconds, "computed": done.computed, "resumed": done.resumed}
            write_json_atomic(out / "timing.json", timing)
            return finish(done)
    except (Refused, FolderLocked, DamagedFile, WorkerDied, OSError) as err:
        print(f"{command}: error: {err}{_hint(err)}", file=sys.stderr)
        return 2


#: what to do after a fault (every finished record is complete and kept)
_HINTS: dict[type, str] = {
    DamagedFile: "; run again with --resume to recompute it",
    WorkerDied: "; the finished runs are saved: run the same command again to compute the rest",
    OSError: "; every file already written is complete: fix the cause and run the same command again to resume",
}


def _hint(err: BaseException) -> str:
    return next((hint for kind, hint in _HINTS.items() if isinstance(err, kind)), "")
