"""Faults of ``reproduce`` and ``benchmark``, injected for real: ``kill -9`` of the main process and of a worker,
two runs on one results folder, a full disk. After each, running the same command again finishes and writes a
summary byte for byte the same as an uninterrupted run's; no partial file is ever read back as a finished run."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from sb3_incrl import jsonio
from sb3_incrl.cli import main
from sb3_incrl.experiments.folder_lock import LOCK_NAME, FolderLocked, folder_lock

#: small runs that take a few seconds in all, so that a kill lands in the middle
COMMANDS = {
    "reproduce": ["reproduce", "maze", "--runs", "5", "--episodes", "200", "--exploration", "softmax"],
    "benchmark": ["benchmark", "--problems", "maze", "--methods", "without,incremental", "--runs", "6",
                  "--episodes", "150", "--exploration", "epsilon_greedy"],
}
#: the files of a folder that must be the same, byte for byte, after an interruption and a resume
SAME_BYTES = {"reproduce": ("summary.json", "steps.csv"), "benchmark": ("summary.json",)}
TOTAL_RUNS = {"reproduce": 5, "benchmark": 6}


def _run_files(out: Path) -> list[Path]:
    return sorted((out / "runs").rglob("run_*.json")) if (out / "runs").is_dir() else []


def _start(command: str, out: Path, *extra: str, stderr=subprocess.DEVNULL) -> subprocess.Popen:
    """The command in a new process (session) of its own, so that the test can kill it and its workers."""
    argv = [sys.executable, "-m", "sb3_incrl", *COMMANDS[command], *extra, "--out", str(out), "--no-progress"]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)


def _wait_for(condition, what: str, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Linux /proc)."""
    found, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            found += children
            todo += children
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _end_session(proc: subprocess.Popen) -> None:
    """Kill whatever the test's command left (its process group: workers orphaned by a kill -9 of their parent)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=60)


def _kill_when(command: str, out: Path, extra: list[str], ready, victim) -> tuple[int, str]:
    """Start the command, wait until ``ready(proc)``, ``kill -9`` the process ``victim(proc)`` names; returns
    the command's exit status and stderr (its session is then killed: workers orphaned by the kill)."""
    with tempfile.TemporaryFile("w+") as stderr:
        proc = _start(command, out, *extra, stderr=stderr)
        try:
            _wait_for(lambda: ready(proc), "the moment to kill", timeout=400)
            os.kill(victim(proc), signal.SIGKILL)
            proc.wait(timeout=400)
        finally:
            _end_session(proc)
        stderr.seek(0)
        return proc.returncode, stderr.read()


def _main_pid(proc: subprocess.Popen) -> int:
    return proc.pid


def _loky_workers(pid: int) -> list[int]:
    return [p for p in _descendants(pid) if "loky" in _cmdline(p) and "resource_tracker" not in _cmdline(p)]


def _ray_workers(pid: int) -> list[int]:
    return [p for p in _descendants(pid) if _cmdline(p).startswith("ray::PoolActor")]


def _finish(command: str, out: Path, capsys, *extra: str) -> str:
    """Run the command to its end in this process (as a user resuming does); returns its stderr."""
    capsys.readouterr()
    assert main([*COMMANDS[command], *extra, "--out", str(out), "--no-progress"]) == 0
    return capsys.readouterr().err


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, bytes]]:
    """Each command run once without a fault (one process): the bytes of its summary files."""
    reference = {}
    for command in COMMANDS:
        out = tmp_path_factory.mktemp(f"{command}_uninterrupted")
        assert main([*COMMANDS[command], "--jobs", "1", "--out", str(out), "--no-progress"]) == 0
        reference[command] = {name: (out / name).read_bytes() for name in SAME_BYTES[command]}
    return reference


def _assert_same_bytes(command: str, out: Path, uninterrupted: dict[str, dict[str, bytes]]) -> None:
    for name, data in uninterrupted[command].items():
        assert (out / name).read_bytes() == data, f"{name} differs from the uninterrupted run's"
    assert len(_run_files(out)) == TOTAL_RUNS[command]
    assert not [p for p in out.rglob("*") if jsonio.TEMPORARY_MARK in p.name or p.name == LOCK_NAME]


# ------------------------------------------------------------------ kill -9
#: one command of each kill runs in the default tier (both share the driver), the other in the slow tier
TIERED = [pytest.param("reproduce"), pytest.param("benchmark", marks=pytest.mark.slow)]


@pytest.mark.parametrize("command", TIERED)
def test_kill_9_of_the_main_process_then_resume_writes_the_uninterrupted_summary(
    command: str, tmp_path: Path, uninterrupted, capsys
) -> None:
    status, _ = _kill_when(command, tmp_path, ["--jobs", "2"], lambda _: len(_run_files(tmp_path)) >= 2, _main_pid)
    assert status == -signal.SIGKILL
    kept = _run_files(tmp_path)
    assert 2 <= len(kept) < TOTAL_RUNS[command], "the kill came too late to test resuming"
    assert not (tmp_path / "summary.json").exists()
    owner = json.loads((tmp_path / LOCK_NAME).read_text())  # the killed run could not release its lock
    err = _finish(command, tmp_path, capsys, "--resume")
    assert f"took over the lock of pid {owner['pid']} on {socket.gethostname()}" in err
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["resumed"]["runs"] == len(kept) and timing["computed"]["runs"] == TOTAL_RUNS[command] - len(kept)
    _assert_same_bytes(command, tmp_path, uninterrupted)


@pytest.mark.parametrize("command", [pytest.param("reproduce", marks=pytest.mark.slow), pytest.param("benchmark")])
def test_kill_9_of_a_worker_ends_the_run_with_a_clear_error_and_resume_finishes(
    command: str, tmp_path: Path, uninterrupted, capsys
) -> None:
    status, err = _kill_when(
        command,
        tmp_path,
        ["--jobs", "2"],
        lambda proc: len(_run_files(tmp_path)) >= 1 and _loky_workers(proc.pid),
        lambda proc: _loky_workers(proc.pid)[0],
    )
    assert status == 2
    assert f"sb3-incrl {command}: error: a loky worker died before finishing its task (TerminatedWorkerError" in err
    assert "the finished runs are saved: run the same command again to compute the rest" in err
    kept = _run_files(tmp_path)
    assert 1 <= len(kept) < TOTAL_RUNS[command]

    _finish(command, tmp_path, capsys)
    _assert_same_bytes(command, tmp_path, uninterrupted)


def test_a_temporary_file_of_a_writer_killed_before_its_rename_is_never_read_as_a_run(
    tmp_path: Path, uninterrupted, capsys
) -> None:
    """What ``kill -9`` in the middle of an atomic write leaves: ``.run_0003.tmp<pid>.json``, half written."""
    _finish("reproduce", tmp_path, capsys, "--jobs", "1")
    folder = tmp_path / "runs" / "softmax"
    whole = (folder / "run_0003.json").read_text()
    (folder / "run_0003.json").unlink()
    half = folder / ".run_0003.tmp99999.json"
    half.write_text(whole[: len(whole) // 2])
    _finish("reproduce", tmp_path, capsys, "--jobs", "1")
    assert json.loads((tmp_path / "timing.json").read_text())["computed"]["runs"] == 1
    assert not half.exists()
    _assert_same_bytes("reproduce", tmp_path, uninterrupted)


def test_a_run_file_holding_another_run_is_named_and_recomputed_with_resume(
    tmp_path: Path, uninterrupted, capsys
) -> None:
    _finish("reproduce", tmp_path, capsys, "--jobs", "1")
    runs = tmp_path / "runs" / "softmax"
    shutil.copy(runs / "run_0000.json", runs / "run_0004.json")  # e.g. a file copied by hand between folders
    assert main([*COMMANDS["reproduce"], "--jobs", "1", "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"file {runs / 'run_0004.json'} is damaged (it holds the record of {{'run': 0}}" in err
    assert "run again with --resume to recompute it" in err
    _finish("reproduce", tmp_path, capsys, "--jobs", "1", "--resume")
    _assert_same_bytes("reproduce", tmp_path, uninterrupted)


@pytest.mark.slow
def test_kill_9_of_the_main_process_under_ray_then_resume_writes_the_uninterrupted_summary(
    tmp_path: Path, uninterrupted, capsys
) -> None:
    pytest.importorskip("ray", reason="the optional extra 'ray' (pip install 'sb3-incrl[ray]') is not installed")
    # results come back in chunks of 4 runs per worker; the kill also leaves the local Ray instance (ended after)
    ready = lambda _: len(_run_files(tmp_path)) >= 1  # noqa: E731
    _kill_when("benchmark", tmp_path, ["--jobs", "1", "--backend", "ray"], ready, _main_pid)
    kept = _run_files(tmp_path)
    assert 1 <= len(kept) < TOTAL_RUNS["benchmark"], "the kill came too late to test resuming"
    _finish("benchmark", tmp_path, capsys, "--jobs", "1")  # the backend is not part of the experiment
    _assert_same_bytes("benchmark", tmp_path, uninterrupted)


@pytest.mark.slow
def test_kill_9_of_a_ray_worker_is_recovered_or_named_and_resume_finishes(
    tmp_path: Path, uninterrupted, capsys
) -> None:
    pytest.importorskip("ray", reason="the optional extra 'ray' (pip install 'sb3-incrl[ray]') is not installed")
    def busy_workers(proc: subprocess.Popen) -> bool:  # in the middle of their tasks (one chunk: no file yet)
        return len(_ray_workers(proc.pid)) == 2 and not time.sleep(1.0) and not _run_files(tmp_path)

    status, err = _kill_when(
        "benchmark", tmp_path, ["--jobs", "2", "--backend", "ray"], busy_workers, lambda p: _ray_workers(p.pid)[0]
    )
    # Ray either re-runs the dead actor's task itself (the run ends well) or reports it (measured: both happen)
    if status != 0:
        assert status == 2
        assert "sb3-incrl benchmark: error: a ray worker died before finishing its task (ActorDiedError: " in err
        _finish("benchmark", tmp_path, capsys, "--jobs", "1")
    _assert_same_bytes("benchmark", tmp_path, uninterrupted)


# ------------------------------------------------------------------ two runs on one folder
def test_a_second_run_on_a_folder_in_use_is_refused_naming_the_folder_and_its_owner(tmp_path: Path, capsys) -> None:
    proc = _start("reproduce", tmp_path, "--jobs", "1")
    try:
        _wait_for(lambda: (tmp_path / LOCK_NAME).is_file() and (tmp_path / LOCK_NAME).stat().st_size > 0, "the lock")
        before = {p: p.stat().st_mtime_ns for p in _run_files(tmp_path)}
        capsys.readouterr()
        assert main([*COMMANDS["reproduce"], "--jobs", "1", "--out", str(tmp_path), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert (f"sb3-incrl reproduce: error: {tmp_path} is in use by pid {proc.pid} on {socket.gethostname()} "
                "(sb3-incrl reproduce, started ") in err
        assert "use another --out" in err
        assert {p: p.stat().st_mtime_ns for p in _run_files(tmp_path) if p in before} == before  # nothing rewritten
        assert proc.wait(timeout=180) == 0  # the owner finishes undisturbed
    finally:
        _end_session(proc)
    assert not (tmp_path / LOCK_NAME).exists() and len(_run_files(tmp_path)) == TOTAL_RUNS["reproduce"]


def test_the_lock_is_exclusive_within_one_process_too_and_released_after(tmp_path: Path) -> None:
    with folder_lock(tmp_path, "first") as stale:
        assert stale is None
        with pytest.raises(FolderLocked, match=rf"{tmp_path} is in use by pid {os.getpid()} on .* \(first, started"):
            with folder_lock(tmp_path, "second"):
                pass
        assert json.loads((tmp_path / LOCK_NAME).read_text())["command"] == "first"  # the refused one left it alone
    assert not (tmp_path / LOCK_NAME).exists()
    with folder_lock(tmp_path, "third") as stale:
        assert stale is None


def test_a_stale_lock_of_a_dead_pid_is_taken_over(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "command": "old"}))
    with folder_lock(tmp_path, "new") as stale:
        assert stale["pid"] == dead.pid
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()


def test_a_lock_naming_a_live_process_of_this_host_is_respected_even_unlocked(tmp_path: Path) -> None:
    """Where ``flock`` is not enforced (some network file systems), the owner's pid still keeps the folder."""
    alive = {"pid": os.getppid(), "host": socket.gethostname(), "command": "sb3-incrl benchmark"}
    (tmp_path / LOCK_NAME).write_text(json.dumps(alive))
    with pytest.raises(FolderLocked, match=f"in use by pid {os.getppid()} on"):
        with folder_lock(tmp_path, "new"):
            pass
    assert json.loads((tmp_path / LOCK_NAME).read_text()) == alive


# ------------------------------------------------------------------ a full disk
def test_a_full_disk_names_the_file_leaves_nothing_half_written_and_resume_finishes(
    tmp_path: Path, uninterrupted, capsys, monkeypatch
) -> None:
    """ENOSPC at the file layer on the fourth run file: half of it reaches the disk, then the write fails."""
    real_write, calls = jsonio.write_bytes, []

    def full_disk(path: Path, data: bytes) -> None:
        calls.append(path)
        if path.name.startswith(".run_0003"):
            real_write(path, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_write(path, data)

    monkeypatch.setattr(jsonio, "write_bytes", full_disk)
    capsys.readouterr()
    assert main([*COMMANDS["reproduce"], "--jobs", "1", "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    target = tmp_path / "runs" / "softmax" / "run_0003.json"
    assert f"sb3-incrl reproduce: error: [Errno 28] cannot write {target}: No space left on device" in err
    assert "every file already written is complete" in err
    assert [p.name for p in _run_files(tmp_path)] == ["run_0000.json", "run_0001.json", "run_0002.json"]
    assert not [p for p in tmp_path.rglob("*") if jsonio.TEMPORARY_MARK in p.name or p.name == LOCK_NAME]

    monkeypatch.setattr(jsonio, "write_bytes", real_write)
    _finish("reproduce", tmp_path, capsys, "--jobs", "1", "--resume")
    _assert_same_bytes("reproduce", tmp_path, uninterrupted)


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A 96 KiB tmpfs (needs root and mount): a file system that really fills up."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=True)


def test_a_really_full_disk_stops_the_run_and_a_resume_elsewhere_gives_the_same_summary(
    tiny_disk: Path, tmp_path: Path, uninterrupted, capsys
) -> None:
    out = tiny_disk / "out"
    capsys.readouterr()
    assert main([*COMMANDS["reproduce"], "--jobs", "1", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and f"cannot write {out}" in err
    kept = _run_files(out)
    assert kept, "the disk filled before the first run: make it larger"
    for path in kept:  # every file left is whole
        json.loads(path.read_text())
    assert not [p for p in out.rglob("*") if jsonio.TEMPORARY_MARK in p.name or p.name == LOCK_NAME]
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)  # the user moves the folder to a larger disk and resumes there
    _finish("reproduce", moved, capsys, "--jobs", "1", "--resume")
    _assert_same_bytes("reproduce", moved, uninterrupted)
