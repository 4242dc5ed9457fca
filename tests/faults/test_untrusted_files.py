"""Saved files are data that is checked, never code that is run or claims that are believed.

A shield's save and a reproduction checkpoint are exchanged like model checkpoints, so a file
here is crafted by someone else: its seal is valid (recomputed with the public sealing
function) and only its content is hostile. Loading one never runs code, refuses malformed or
inconsistent fields naming them, and re-derives the optimistic fallback's cost from the model
instead of reading it. A full disk during a write ends in one line naming the file, leaves
the target as it was and no temporary behind, and the run resumes once space is freed."""

from __future__ import annotations

import errno
import math
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from models import Interrupt, stop_at

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, SafeWrapper, _io
from safe_shield.errors import DamagedFileError
from safe_shield.evaluation import evaluate
from safe_shield.experiments import Task, run_experiment, run_task

ROOT = Path(__file__).resolve().parents[2]
K = 20


class _RunsCode:
    """Unpickling this writes ``marker``: what a crafted pickle can do (anything)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def _shield(fallback: str = "optimistic") -> tuple[SafeWrapper, gym.Env]:
    env = gym.make("AlwaysSafe/Factored-v0")
    return SafeWrapper(env, AbstractSafetyModel.from_env(env), fallback=fallback, seed=1), env


def _play(wrapper: SafeWrapper, episodes: int, seed: int | None = 3) -> list[tuple]:
    """Run ``episodes`` proposing nothing (every episode runs π_A); each step's (obs, reward,
    executed action, mode)."""
    out = []
    for k in range(episodes):
        obs, info = wrapper.reset(seed=seed if k == 0 else None)
        done = False
        while not done:
            obs, reward, terminated, truncated, step = wrapper.step(0)
            out.append((obs, reward, step["shield"]["executed"], step["shield"]["mode"]))
            done = terminated or truncated
    return out


def _decoded(path: Path) -> tuple[str, int, object]:
    kind, version, payload = _io.read_sealed_any(path)
    return kind, version, _io.decode_data(payload)


def _reseal(path: Path, change: Callable[[dict], None]) -> None:
    """Apply ``change`` to the stored state of ``path`` and seal it again (a valid seal)."""
    kind, version, state = _decoded(path)
    change(state)
    _io.write_sealed(path, _io.encode_data(state), kind=kind, version=version)


def _set(path: str, value: object) -> Callable[[dict], None]:
    """A change setting the field at the dotted ``path`` (list indices as numbers)."""
    *parents, last = path.split(".")

    def key(node: object, part: str) -> int | str:
        return int(part) if isinstance(node, (list, np.ndarray)) else part

    def change(state: dict) -> None:
        node = state
        for part in parents:
            node = node[key(node, part)]
        node[key(node, last)] = value
    return change


# --- (a) a crafted pickle never runs ----------------------------------------------------------

@pytest.mark.parametrize("version", [2, 3, 4])
def test_a_crafted_shield_file_runs_no_code(tmp_path: Path, version: int) -> None:
    """Before: a sealed pickle whose ``__reduce__`` writes a marker, sealed as the current
    shield-state version 2, wrote the marker inside ``SafeWrapper.load``."""
    marker, path = tmp_path / "marker", tmp_path / "shield.save"
    payload = pickle.dumps({"fingerprint": _RunsCode(marker), "counts": _RunsCode(marker)})
    _io.write_sealed(path, payload, kind="shield-state", version=version)
    wrapper, _ = _shield()
    with pytest.raises(DamagedFileError) as info:
        wrapper.load(path)
    assert not marker.exists()
    assert info.value.path == path
    if version == 2:  # the pickled format of earlier versions: refused, saying why
        assert "earlier version" in info.value.reason and "pickle" in info.value.reason
        assert "cannot be loaded safely" in info.value.reason
    elif version == 3:  # the data format before the start counts: refused unread
        assert "format version 3, this safe_shield reads version 4" in info.value.reason
    else:
        assert "not a data payload" in info.value.reason
    assert wrapper.counts.episodes == 0


@pytest.mark.parametrize("version", [3, 4, 5])
def test_a_crafted_checkpoint_runs_no_code(tmp_path: Path, version: int) -> None:
    """Before: the same payload as a checkpoint (version 3) wrote the marker when the task
    resumed, before the checkpoint was found not to be one."""
    marker = tmp_path / "marker"
    ckpt = Task("simple", "OptCMDP", 0, K).checkpoint_path(tmp_path)
    ckpt.parent.mkdir(parents=True)
    payload = pickle.dumps({"task": _RunsCode(marker), "episode": 5, "rows": [],
                            "agent": {}, "env_rng": {}})
    _io.write_sealed(ckpt, payload, kind="checkpoint", version=version)
    with pytest.raises(DamagedFileError) as info:
        run_task("simple", "OptCMDP", 0, K, tmp_path)
    assert not marker.exists()
    assert info.value.path == ckpt
    if version == 3:
        assert "earlier version" in info.value.reason and "pickle" in info.value.reason
        assert "delete it to re-run that task" in str(info.value)
    elif version == 4:  # the data format before the agents' start counts: refused unread
        assert "format version 4, this safe_shield reads version 5" in info.value.reason
    else:
        assert "not a data payload" in info.value.reason
    assert ckpt.exists()  # left for the user to judge


# --- (b) the optimistic plan's cost is recomputed, never read -------------------------------

#: Always action a: Factored (H = 2) is at x = 1 at t = 1 whatever is played, where a costs 1,
#: so this abstract policy's cost is exactly 1 on every model, ten times ĉ = 0.1.
ALWAYS_A = np.tile([[1.0, 0.0]], (2, 3, 1))


def test_a_swapped_fallback_plan_is_refused(tmp_path: Path) -> None:
    """Before: the plan replaced by "always a" (true cost 1.0) claiming cost 0 was loaded and
    every following episode ran it."""
    wrapper, env = _shield()
    _play(wrapper, 20)
    path = tmp_path / "shield.save"
    wrapper.save(path)
    model = wrapper.model
    assert evaluate(env.unwrapped.cmdp, model.lift(ALWAYS_A)).cost == 1.0  # the hand value

    def swap(state: dict) -> None:
        state["planned_fallback"] = ALWAYS_A.copy()

    _reseal(path, swap)
    restored, _ = _shield()
    with pytest.raises(DamagedFileError, match=r"planned_fallback.*cost 1\.0 .*exceeds.*0\.1"):
        restored.load(path)
    assert restored.counts.episodes == 0  # nothing of the file was taken
    # A claimed cost next to the plan is no field of the format either.
    _reseal(path, lambda state: state.update(planned_fallback_cost=0.0))
    with pytest.raises(DamagedFileError, match="planned_fallback_cost"):
        restored.load(path)


def test_the_restored_plan_keeps_its_recomputed_cost(tmp_path: Path) -> None:
    """The plan's cost after a load is the model's exact cost of the stored table."""
    wrapper, _ = _shield()
    _play(wrapper, 20)
    wrapper.save(tmp_path / "shield.save")
    restored, _ = _shield()
    restored.load(tmp_path / "shield.save")
    _, _, state = _decoded(tmp_path / "shield.save")
    table = state["planned_fallback"]
    planned = restored._fallback.configured.planned
    assert np.array_equal(planned[0], wrapper.model.lift(table))
    assert planned[1] == wrapper.model.abstract_cost(table)
    assert planned[1] == wrapper._fallback.configured.planned[1]


# --- (c) every field is checked, naming it --------------------------------------------------

_SHIELD_CHANGES = [
    ("counts.values.0", -3, r"counts.*values"),
    ("counts.reward_sum", np.zeros((2, 2)), r"counts.*reward_sum.*shape"),
    ("counts.cost_sum", np.full((6, 2), np.nan), r"counts.*cost_sum.*not finite"),
    ("counts.episodes", np.array(2.5), r"counts.*episodes"),
    ("statistics.episodes", -1, r"statistics\.episodes"),
    ("statistics.steps", 2.5, r"statistics\.steps"),
    ("statistics.cumulative_cost", math.nan, r"statistics\.cumulative_cost"),
    ("statistics.certified_episodes", 10**6, r"statistics"),
    ("rng.state.inc", "x", r"rng"),
    ("rng.bit_generator", "MT19937", r"rng"),
    ("rewards_seen", [math.nan, 1.0], r"rewards_seen"),
    ("rewards_seen", [2.0, 1.0], r"rewards_seen"),
    ("monitor.flagged", [[7, 0]], r"monitor\.flagged"),
    ("monitor.flagged", [[0.5, 0]], r"monitor\.flagged"),
    # x = 0 and x = 1 have one successor block each: only an impossible block flags them.
    ("monitor.flagged", [[0, 0]], r"monitor\.flagged\[0\]"),
    ("monitor.flagged", [[1, 1]], r"monitor\.flagged\[0\]"),
    ("fallback_at_last_plan", np.zeros((3, 2), dtype=np.int64), r"fallback_at_last_plan"),
    ("fallback_at_last_plan", np.full((6, 2), 10**6), r"fallback_at_last_plan"),
    ("planned_fallback", np.full((2, 3, 2), np.nan), r"planned_fallback"),
    ("planned_fallback", np.ones((2, 3, 2)), r"planned_fallback"),
    ("planned_fallback", None, r"planned_fallback"),
]


@pytest.mark.parametrize(("field", "value", "named"), _SHIELD_CHANGES,
                         ids=[f"{f}={v!r}"[:40] for f, v, _ in _SHIELD_CHANGES])
def test_a_malformed_shield_field_is_refused_naming_it(tmp_path: Path, field: str,
                                                       value: object, named: str) -> None:
    wrapper, _ = _shield()
    _play(wrapper, 30)
    path = tmp_path / "shield.save"
    wrapper.save(path)
    _reseal(path, _set(field, value))
    restored, _ = _shield()
    with pytest.raises(DamagedFileError, match=named) as info:
        restored.load(path)
    assert info.value.path == path
    assert restored.counts.episodes == 0 and restored.statistics.episodes == 0


def test_a_malformed_state_dict_is_refused_in_memory_too() -> None:
    wrapper, _ = _shield()
    _play(wrapper, 10)
    state = wrapper.state_dict()
    state["statistics"] = {**state["statistics"], "overrides": -2}
    restored, _ = _shield()
    with pytest.raises(ValueError, match=r"statistics\.overrides"):
        restored.load_state_dict(state)
    assert restored.statistics.episodes == 0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real checkpoint of OptCMDP on Simple after 10 of K episodes."""
    out = tmp_path_factory.mktemp("checkpoint")
    with pytest.raises(Interrupt):
        run_task("simple", "OptCMDP", 0, K, out, checkpoint_every=5, progress=stop_at(12))
    return out


_CHECKPOINT_CHANGES = [
    ("agent.counts.values.0", -1, r"agent\.counts.*values"),
    ("agent.counts.episodes", np.array(9), r"agent\.counts\.episodes"),
    ("agent.plans", -1, r"agent\.plans"),
    ("agent.policy", np.full((6, 6, 2), np.nan), r"agent\.policy"),
    ("agent.at_last_plan", np.zeros((2, 2), dtype=np.int64), r"agent\.at_last_plan"),
    ("agent.rng.state.state", -1, r"agent\.rng"),
    ("env_rng.state.inc", 1.5, r"env_rng"),
    ("rows.expected_cost.3", math.nan, r"rows\.expected_cost"),
    ("rows.replanned.3", 7, r"rows\.replanned"),
    ("episode", 10.0, r"episode"),
]


@pytest.mark.parametrize(("field", "value", "named"), _CHECKPOINT_CHANGES,
                         ids=[f for f, _, _ in _CHECKPOINT_CHANGES])
def test_a_malformed_checkpoint_field_is_refused_naming_it(
        tmp_path: Path, checkpoint: Path, field: str, value: object, named: str) -> None:
    out = tmp_path / "out"
    shutil.copytree(checkpoint, out)
    ckpt = Task("simple", "OptCMDP", 0, K).checkpoint_path(out)
    _reseal(ckpt, _set(field, value))
    with pytest.raises(DamagedFileError, match=named) as info:
        run_task("simple", "OptCMDP", 0, K, out)
    assert info.value.path == ckpt
    assert "delete it to re-run that task" in str(info.value)


# --- (d) round trips ---------------------------------------------------------------------------

def test_data_round_trip_is_exact() -> None:
    """The generic pair restores every JSON scalar and array exactly (dtype, shape, bits)."""
    tree = {"ints": [0, -7, 2**127 + 3], "floats": [0.1, -0.0, 1e308, math.inf, -math.inf],
            "text": "π_A\nline", "flags": [True, False, None],
            "nested": {"a": {"b": [np.arange(6, dtype=np.int64).reshape(2, 3)]}},
            "f32": np.array([1.5, np.nan], dtype=np.float32), "empty": np.zeros((0, 4)),
            "bool": np.array([[True], [False]]), "scalar": np.array(7, dtype=np.uint8),
            "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3))}
    back = _io.decode_data(_io.encode_data(tree))
    assert back.keys() == tree.keys()
    assert back["ints"] == tree["ints"] and back["text"] == tree["text"]
    assert back["flags"] == tree["flags"]
    assert [math.copysign(1, x) for x in back["floats"]] == [1, -1, 1, 1, -1]
    assert back["floats"] == tree["floats"]
    for key in ("f32", "empty", "bool", "scalar", "fortran"):
        assert back[key].dtype == tree[key].dtype and back[key].shape == tree[key].shape
        assert back[key].tobytes() == np.ascontiguousarray(tree[key]).tobytes()
    assert np.array_equal(back["nested"]["a"]["b"][0], tree["nested"]["a"]["b"][0])
    for bad in ({"x": object()}, {1: 2}, {"x": np.array(["s"])},
                {"x": np.array([object()], dtype=object)}, {"$array": 0}):
        with pytest.raises((TypeError, ValueError)):
            _io.encode_data(bad)


def test_a_save_and_its_reload_save_are_the_same_file(tmp_path: Path) -> None:
    """save → load → save writes the same bytes, and the reloaded shield runs the same
    episodes as the one that never stopped."""
    wrapper, env = _shield()
    _play(wrapper, 30)
    wrapper.save(tmp_path / "a.save")
    restored, env2 = _shield()
    restored.load(tmp_path / "a.save")
    restored.save(tmp_path / "b.save")
    assert (tmp_path / "a.save").read_bytes() == (tmp_path / "b.save").read_bytes()
    env2.unwrapped.np_random.bit_generator.state = env.unwrapped.np_random.bit_generator.state
    assert _play(restored, 30, seed=None) == _play(wrapper, 30, seed=None)


# --- a full disk -----------------------------------------------------------------------------

def _target(temporary: str) -> Path:
    """The file a ``.<name>.<random>.tmp`` temporary of an atomic write replaces."""
    path = Path(temporary)
    return path.with_name(path.name[1:].rsplit(".", 2)[0])


def _full_disk(monkeypatch: pytest.MonkeyPatch, full: Callable[[Path], bool]) -> None:
    """Inject ENOSPC into the atomic write of every target that ``full(target)`` selects: the
    fsync of its temporary fails as a full disk makes a buffered write fail."""
    real_mkstemp, real_fsync = tempfile.mkstemp, os.fsync
    temporaries: dict[int, str] = {}

    def mkstemp(*args, **kwargs):
        fd, name = real_mkstemp(*args, **kwargs)
        temporaries[fd] = name
        return fd, name

    def fsync(fd: int) -> None:
        name = temporaries.pop(fd, None)
        if name is not None and full(_target(name)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fsync", fsync)


def _temporaries(folder: Path) -> list[Path]:
    return sorted(folder.rglob(".*.tmp"))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    run_experiment(["simple"], seeds=1, episodes=K, workers=1, out_dir=out, progress=False)
    return out


def test_a_full_disk_at_a_checkpoint_leaves_the_last_one_and_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, reference: Path) -> None:
    """Before: the ENOSPC was a task failure with a raw traceback, raised only after every
    other task had run (and failed at its own checkpoint)."""
    out = tmp_path / "out"
    ckpt = Task("simple", "OptCMDP", 0, K).checkpoint_path(out)
    writes: list[bytes] = []

    def full(target: Path) -> bool:
        if target != ckpt:
            return False
        writes.append(ckpt.read_bytes() if ckpt.exists() else b"")
        return len(writes) == 2  # the first checkpoint is written, the second finds no space

    _full_disk(monkeypatch, full)
    with pytest.raises(OSError) as info:
        run_experiment(["simple"], seeds=1, episodes=K, workers=1, out_dir=out,
                       progress=False, checkpoint_every=5)
    message = str(info.value)
    assert info.value.errno == errno.ENOSPC
    assert "\n" not in message and message.startswith(f"{ckpt}: ")
    assert "no space left" in message and "bytes" in message and "free" in message
    assert len(writes) == 2 and ckpt.read_bytes() == writes[1]  # the first, untouched
    assert _temporaries(out) == []
    # The run stopped there: no other task ran on the full disk.
    assert not any((out / "simple" / "runs").glob("*.csv"))

    monkeypatch.undo()  # space freed
    run_experiment(["simple"], seeds=1, episodes=K, workers=1, out_dir=out, progress=False,
                   checkpoint_every=5)
    assert (out / "simple" / "episodes.csv").read_bytes() == (
        reference / "simple" / "episodes.csv").read_bytes()
    assert not ckpt.exists()


def test_a_full_disk_in_reproduce_is_one_line_and_the_same_command_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        reference: Path) -> None:
    """Before: a raw traceback (TaskFailure with the OSError inside), exit by exception."""
    from safe_shield.cli import main

    out = tmp_path / "out"
    task_csv = Task("simple", "AlwaysSafe-abstract", 0, K).csv_path(out)
    _full_disk(monkeypatch, lambda target: target == task_csv)
    argv = ["reproduce", "simple", "--seeds", "1", "--episodes", str(K), "--workers", "1",
            "--out", str(out), "--no-progress"]
    assert main(argv) != 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"safe-shield: {task_csv}: no space left")
    assert "bytes" in lines[0] and "free" in lines[0] and "re-run the same command" in lines[0]
    assert not task_csv.exists() and not task_csv.with_name(task_csv.name + ".sha256").exists()
    assert _temporaries(out) == []

    monkeypatch.undo()
    assert main(argv) == 0
    assert (out / "simple" / "episodes.csv").read_bytes() == (
        reference / "simple" / "episodes.csv").read_bytes()


def test_a_full_disk_in_any_atomic_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A sealed file, a checked file with its sidecar and a streamed write (a figure): each
    full disk is a DiskFullError naming the file, the old content stays, no temporary is
    left; the error survives the trip back from a worker process (pickling)."""
    from safe_shield.errors import DiskFullError

    sealed, text, figure = tmp_path / "a.save", tmp_path / "b.csv", tmp_path / "c.png"
    _io.write_sealed(sealed, b"old", kind="k", version=1)
    _io.write_checked(text, "old\n", kind="k", version=1)
    figure.write_bytes(b"old")
    before = {p: p.read_bytes() for p in tmp_path.iterdir()}
    _full_disk(monkeypatch, lambda target: True)
    with pytest.raises(DiskFullError) as info:
        _io.write_sealed(sealed, b"x" * 1000, kind="k", version=1)
    assert info.value.path == sealed and info.value.exact
    # The header line (magic, layout, kind, version, size, 64 hex digits, newline), then 1000.
    assert info.value.needed == len(b"safe-shield-sealed 1 k 1 1000 ") + 64 + 1 + 1000
    with pytest.raises(DiskFullError) as info:
        _io.write_checked(text, "new text\n", kind="k", version=1)
    assert info.value.path == text and info.value.needed > len("new text\n")
    with pytest.raises(DiskFullError) as info:
        with _io.atomic_open(figure, "wb") as handle:
            handle.write(b"y" * 5000)
    assert info.value.path == figure and not info.value.exact
    assert "more than 5000 bytes" in str(info.value)
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == before
    copy = pickle.loads(pickle.dumps(info.value))
    assert (type(copy), str(copy), copy.errno) == (DiskFullError, str(info.value), errno.ENOSPC)


def _user_namespaces() -> bool:
    try:
        done = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "true"],
                              capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _user_namespaces(),
                    reason="needs a private tmpfs (unshare --user --mount)")
def test_a_really_full_tmpfs_with_a_pool(tmp_path: Path, reference: Path) -> None:
    """A real 40 kB tmpfs, two pool workers: the run ends in one line naming the file that
    did not fit; after the tmpfs grows the same command finishes with the reference bytes."""
    folder = tmp_path / "small"
    folder.mkdir()
    command = [sys.executable, "-m", "safe_shield.cli", "reproduce", "simple", "--seeds", "1",
               "--episodes", str(K), "--workers", "2", "--out", str(folder / "out"),
               "--no-progress"]
    quoted = " ".join(f"'{part}'" for part in command)
    script = (f"mount -t tmpfs -o size=40k tmpfs '{folder}' && "
              f"{{ {quoted}; echo \"exit $?\" >&2; }} && "
              f"mount -o remount,size=4m '{folder}' && {quoted} && "
              f"cp '{folder}/out/simple/episodes.csv' '{tmp_path}/episodes.csv' && "
              f"find '{folder}' -name '.*.tmp' >&2")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), str(ROOT / "envs"), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
                           script], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 2, done.stderr  # the one line, then the exit status
    assert lines[0].startswith(f"safe-shield: {folder}/out/") and "no space left" in lines[0]
    assert lines[1] != "exit 0"
    assert (tmp_path / "episodes.csv").read_bytes() == (
        reference / "simple" / "episodes.csv").read_bytes()
