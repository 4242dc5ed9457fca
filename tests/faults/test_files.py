"""Files safe_shield reads back are verified, never trusted: bit flips, cut rows, re-sealed
inconsistent checkpoints and saves loaded into another shield are refused with the file named
and the fix said; results honour the umask; stale temporaries of a killed write are removed.

Every damaged file here is a real file written by the code, damaged afterwards; every kill is
a real SIGKILL of a real process."""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from models import Interrupt, stop_at

import safe_shield  # noqa: F401  (registers the envs)
from safe_shield import AbstractSafetyModel, SafeWrapper
from safe_shield.config import ConfidenceConfig
from safe_shield.counts import TransitionCounts
from safe_shield.errors import DamagedFileError, DamagedFilesError, StateMismatchError
from safe_shield.evaluation import evaluate
from safe_shield.experiments import COLUMNS, Task, read_csv, run_experiment, run_task

ROOT = Path(__file__).resolve().parents[2]
#: The reproduction these tests damage: every agent of Simple, one seed, K = 20.
K = 20


def _flip(path: Path, position: int, bit: int = 0) -> None:
    data = bytearray(path.read_bytes())
    data[position] ^= 1 << bit
    path.write_bytes(bytes(data))


def _cli(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "safe_shield.cli", *argv], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def _interrupted_checkpoint(out: Path, agent: str = "OptCMDP") -> Path:
    """A real checkpoint of ``agent`` on Simple after 10 of K episodes."""
    with pytest.raises(Interrupt):
        run_task("simple", agent, 0, K, out, checkpoint_every=5, progress=stop_at(12))
    path = Task("simple", agent, 0, K).checkpoint_path(out)
    assert path.exists()
    return path


def _factored_shield(**kwargs) -> tuple[SafeWrapper, gym.Env]:
    env = gym.make("AlwaysSafe/Factored-v0")
    model = kwargs.pop("model", None) or AbstractSafetyModel.from_env(env)
    return SafeWrapper(env, model, seed=1, **kwargs), env


def _play(wrapper: SafeWrapper, episodes: int) -> None:
    wrapper.reset(seed=3)
    for k in range(episodes):
        if k:
            wrapper.reset()
        done = False
        while not done:
            _, _, terminated, truncated, _ = wrapper.step(0)
            done = terminated or truncated


# --- case 1: checkpoints and finished task files of the reproduction -------------------------

@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted reproduction of Simple and Factored: every agent, seed 0, K episodes."""
    out = tmp_path_factory.mktemp("reference")
    run_experiment(["simple", "factored"], seeds=1, episodes=K, workers=1, out_dir=out,
                   progress=False)
    return out


def _reproduce(out: Path) -> subprocess.CompletedProcess:
    return _cli("reproduce", "simple", "--seeds", "1", "--episodes", str(K), "--out", str(out),
                "--workers", "1", "--no-progress")


def _line_for(path: Path, output: str) -> str:
    (line,) = [ln for ln in output.splitlines() if ln.startswith(f"{path}: ")]
    return line


def test_flipped_bit_in_a_checkpoint_is_reported_after_the_other_tasks(
        tmp_path: Path, reference: Path) -> None:
    """Before: one flipped bit (the last of a stored expected value) resumed with exit 0 and
    changed that row of episodes.csv."""
    out = tmp_path / "damaged"
    ckpt = _interrupted_checkpoint(out, "OptCMDP")
    # Flip the last mantissa bit of episode 5's expected value where the checkpoint stores it
    # (the float64 column of the rows, little-endian: the low byte first).
    value = read_csv(Task("simple", "OptCMDP", 0, K).csv_path(reference))[4]["expected_value"]
    stored = ckpt.read_bytes().find(struct.pack("<d", value))
    assert stored > 0
    _flip(ckpt, stored)

    result = _reproduce(out)
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert _line_for(ckpt, output).endswith("delete it to re-run that task")
    # The other five tasks ran to the end; the damaged file is left for the user to judge.
    others = ("AbsOptCMDP-ground", "AlwaysSafe-abstract", "AlwaysSafe-test",
              "AlwaysSafe-test-0.9", "AlwaysSafe-alpha")
    assert all(Task("simple", a, 0, K).csv_path(out).exists() for a in others)
    assert ckpt.exists() and not Task("simple", "OptCMDP", 0, K).csv_path(out).exists()
    assert not (out / "simple" / "episodes.csv").exists()  # not aggregated without it

    # Doing what the line says gives the uninterrupted results, byte for byte.
    ckpt.unlink()
    result = _reproduce(out)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (out / "simple" / "episodes.csv").read_bytes() == (
        reference / "simple" / "episodes.csv").read_bytes()


def _cut_last_bytes(text: bytes) -> bytes:
    return text[:-2] + b"\n"  # the last row loses its final character


def _drop_last_row(text: bytes) -> bytes:
    return text[:text.rstrip(b"\n").rfind(b"\n") + 1]


def _change_a_digit(text: bytes) -> bytes:
    lines = text.split(b"\n")
    fields = lines[10].split(b",")
    cost = fields[3]  # episode 10's expected_cost, e.g. 3.0 -> 3.1
    assert cost[-1:].isdigit()
    fields[3] = cost[:-1] + bytes([cost[-1] ^ 1])  # still a digit
    lines[10] = b",".join(fields)
    return b"\n".join(lines)


@pytest.mark.parametrize("damage", [_cut_last_bytes, _drop_last_row, _change_a_digit])
def test_damaged_task_file_is_reported_and_the_other_setups_aggregated(
        tmp_path: Path, reference: Path, damage) -> None:
    """Before: a dropped last row was aggregated silently (19 episodes of 20), a changed digit
    was read as another expected cost, and a cut last row stopped the whole run with a bare
    ValueError (no setup aggregated)."""
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    task = Task("simple", "AlwaysSafe-test", 0, K)
    path = task.csv_path(out)
    path.write_bytes(damage(path.read_bytes()))
    episodes = out / "simple" / "episodes.csv"
    stamp = episodes.stat().st_mtime_ns
    with pytest.raises(DamagedFilesError) as info:
        run_experiment(["simple", "factored"], seeds=1, episodes=K, workers=1, out_dir=out,
                       progress=False)
    assert [f.path for f in info.value.files] == [path]
    assert _line_for(path, str(info.value)).endswith("delete it to re-run that task")
    assert episodes.stat().st_mtime_ns == stamp  # Simple is not re-aggregated ...
    assert (out / "factored" / "summary.csv").exists()  # ... the other setup is
    path.unlink()
    run_experiment(["simple"], seeds=1, episodes=K, workers=1, out_dir=out, progress=False)
    assert episodes.read_bytes() == (reference / "simple" / "episodes.csv").read_bytes()


def _sealed_file(kind: str, tmp_path: Path) -> tuple[Path, callable]:
    """A real file of ``kind`` and the public call that reads it back."""
    if kind == "checkpoint":
        path = _interrupted_checkpoint(tmp_path, "AlwaysSafe-test")

        def resume() -> None:  # stops as soon as the checkpoint has been read back
            with pytest.raises(Interrupt):
                run_task("simple", "AlwaysSafe-test", 0, K, tmp_path, progress=stop_at(10))
        return path, resume
    if kind == "shield":
        wrapper, _ = _factored_shield()
        _play(wrapper, 30)
        path = tmp_path / "shield.save"
        wrapper.save(path)
        return path, lambda: _factored_shield()[0].load(path)
    if kind == "counts":
        wrapper, _ = _factored_shield()
        _play(wrapper, 30)
        path = tmp_path / "counts.npz"
        wrapper.counts.save(path)
        return path, lambda: TransitionCounts.load(path)
    assert kind == "compare"
    from safe_shield.experiments.compare import run_compare
    from safe_shield.experiments.configurations import Configuration, read_result

    run_compare("AlwaysSafe/Factored-v0", agents=("alwayssafe",), shields=(True,), seeds=1,
                episodes=10, out_dir=tmp_path, progress=False)
    config = Configuration("AlwaysSafe/Factored-v0", "alwayssafe", True, 0, 10)
    path = config.result_path(tmp_path)
    return path, lambda: read_result(path, config)


@pytest.mark.parametrize("kind", ["checkpoint", "shield", "counts", "compare"])
def test_every_flipped_bit_of_a_stored_state_is_detected(tmp_path: Path, kind: str) -> None:
    """Before: most flips in a pickle (the format of earlier versions) or an .npz loaded
    silently with other numbers."""
    path, read = _sealed_file(kind, tmp_path)
    read()  # the intact file reads back
    size = path.stat().st_size
    # Every byte of the header, then bytes spread over the payload, one bit each.
    positions = sorted({*range(min(size, 160)), *np.linspace(160, size - 1, 96).astype(int)})
    for position in positions:
        bit = position % 8
        _flip(path, position, bit)
        with pytest.raises(DamagedFileError) as info:
            read()
        assert info.value.path == path, (position, bit)
        assert str(info.value).startswith(f"{path}: "), str(info.value)
        _flip(path, position, bit)
    read()


def test_shield_save_with_two_flipped_bits_is_refused(tmp_path: Path) -> None:
    """Before: two flipped high bits of the counts of (x = 0, a) → (1, 0) loaded silently; the
    shield then believed y = 1 almost never follows and certified "a at (1, 1) w.p. 0.2",
    whose true cost 0.18 exceeds ĉ = 0.1."""
    wrapper, env = _factored_shield()
    _play(wrapper, 200)
    path = tmp_path / "shield.save"
    wrapper.save(path)
    cmdp = env.unwrapped.cmdp
    risky = np.zeros((cmdp.horizon, cmdp.n_states, cmdp.n_actions))
    risky[..., 1] = 1.0
    risky[:, 3] = (0.2, 0.8)  # state (x = 1, y = 1): action a (cost 1) w.p. 0.2
    assert evaluate(cmdp, risky).cost == pytest.approx(0.18)
    assert not wrapper.certify(risky).certified
    # Make the counts (x = 0, y, a) → (x = 1, y = 0) huge: two bits, one per y.
    # The counts are saved as their observed entries (rows s·A + a, cols s', values).
    state = wrapper.counts.state_dict()
    data = path.read_bytes()
    start = data.find(state["values"].tobytes())
    assert start > 0
    keys = (state["rows"] * cmdp.n_states + state["cols"]).tolist()
    for s in (0, 1):
        index = keys.index((s * cmdp.n_actions + 0) * cmdp.n_states + 2)
        _flip(path, start + 8 * index + 5, 0)  # + 2**40
    restored, _ = _factored_shield()
    with pytest.raises(DamagedFileError, match="checksum"):
        restored.load(path)
    assert restored.counts.episodes == 0  # nothing of the damaged file was taken


def test_checkpoint_rows_disagreeing_with_its_counter_are_damage(tmp_path: Path) -> None:
    """A checkpoint that verifies but whose rows are fewer than its episode counter (as a bug
    writing it would leave) is damage, not a state to resume from."""
    from safe_shield import _io

    ckpt = _interrupted_checkpoint(tmp_path)
    kind, version, payload = _io.read_sealed_any(ckpt)
    state = _io.decode_data(payload)
    assert state["episode"] == len(state["rows"]["episode"]) == 10
    rows = state["rows"]
    state["rows"] = {name: column[:-1] for name, column in rows.items()}
    _io.write_sealed(ckpt, _io.encode_data(state), kind=kind, version=version)
    with pytest.raises(DamagedFileError, match="9 rows for 10 episodes"):
        run_task("simple", "OptCMDP", 0, K, tmp_path)
    # Ten rows of episodes 1..9 and 11: rows that are not episodes 1..n are damage too.
    state["rows"] = {**rows, "episode": np.array([*range(1, 10), 11])}
    _io.write_sealed(ckpt, _io.encode_data(state), kind=kind, version=version)
    with pytest.raises(DamagedFileError, match="not episodes 1..10 in order"):
        run_task("simple", "OptCMDP", 0, K, tmp_path)


@pytest.mark.parametrize(("change", "named"), [
    ({"confidence": ConfidenceConfig(preset="paper")}, "confidence"),
    ({"bound": 0.2}, "cost_bound"),
    ({"model": "costs"}, "model"),
    ({"tighten": False}, "tighten"),
    ({"method": "lp"}, "method"),
    ({"fallback": "optimistic"}, "fallback"),
])
def test_a_save_loads_only_into_a_shield_configured_alike(tmp_path: Path, change: dict,
                                                         named: str) -> None:
    """Before: the counts of one shield loaded into a shield with another preset, bound or
    model, which then certified against Ξ of data it never saw under its assumptions."""
    wrapper, _ = _factored_shield()
    _play(wrapper, 20)
    wrapper.save(tmp_path / "shield.save")
    env = gym.make("AlwaysSafe/Factored-v0")
    model = AbstractSafetyModel.from_env(env)
    kwargs = {k: v for k, v in change.items() if k not in ("bound", "model")}
    if "bound" in change:
        model = AbstractSafetyModel(model.phi, model.transitions, model.costs, model.initial,
                                    model.horizon, change["bound"], model.terminal)
    if "model" in change:
        costs = model.costs.copy()
        costs[0, 0] = 0.05  # action a at x = 0 costs a little
        model = AbstractSafetyModel(model.phi, model.transitions, costs, model.initial,
                                    model.horizon, model.cost_bound, model.terminal)
    other = SafeWrapper(env, model, seed=1, **kwargs)
    with pytest.raises(StateMismatchError, match=named) as info:
        other.load(tmp_path / "shield.save")
    assert "saved" in str(info.value)
    assert other.counts.episodes == 0
    # The same configuration loads.
    same, _ = _factored_shield()
    same.load(tmp_path / "shield.save")
    assert same.counts.episodes == 20


# --- case 3: permissions and stale temporaries ----------------------------------------------

@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_results_honour_the_umask(tmp_path: Path, umask: int) -> None:
    """Before: every result was 0600 (mkstemp's mode) whatever the umask."""
    from safe_shield.experiments.compare import run_compare

    previous = os.umask(umask)
    try:
        run_experiment(["simple"], seeds=1, episodes=3, workers=1, out_dir=tmp_path / "rep",
                       progress=False)
        run_compare("AlwaysSafe/Factored-v0", agents=("alwayssafe",), shields=(True,),
                    seeds=1, episodes=3, out_dir=tmp_path / "cmp", progress=False)
        wrapper, _ = _factored_shield()
        _play(wrapper, 2)
        wrapper.save(tmp_path / "shield.save")
        wrapper.counts.save(tmp_path / "counts.npz")
    finally:
        os.umask(previous)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) >= 15
    assert {p.stat().st_mode & 0o777 for p in files} == {0o666 & ~umask}


def _killed_while_writing(targets: list[Path]) -> None:
    """SIGKILL a process in the middle of an atomic write of each of ``targets``."""
    script = textwrap.dedent(f"""
        import contextlib, sys, time
        from safe_shield._io import atomic_open
        with contextlib.ExitStack() as stack:
            for target in {[str(t) for t in targets]!r}:
                stack.enter_context(atomic_open(target, "w")).write("half a fi")
            print("writing", flush=True)
            time.sleep(60)
    """)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            env=env)
    try:
        assert proc.stdout.readline() == "writing\n"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


def test_stale_temporaries_are_matched_by_name_and_sidecar_only(tmp_path: Path) -> None:
    from safe_shield._io import remove_stale_temporaries

    names = [".a.csv.x1.tmp", ".a.csv.sha256.x2.tmp", ".a.csvx.x3.tmp", ".b.csv.x4.tmp",
             "a.csv.x5.tmp", ".a.csv.x6.tmpx"]
    for name in names:
        (tmp_path / name).write_text("partial")
    removed = remove_stale_temporaries([tmp_path / "a.csv", tmp_path / "missing" / "c.csv"])
    assert sorted(p.name for p in removed) == [".a.csv.sha256.x2.tmp", ".a.csv.x1.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(set(names) - {
        ".a.csv.x1.tmp", ".a.csv.sha256.x2.tmp"})


def test_stale_temporaries_of_a_killed_write_are_removed_by_the_next_run(
        tmp_path: Path) -> None:
    """Before: the .<name>.*.tmp files of a killed write stayed forever."""
    from safe_shield.experiments.compare import run_compare

    rep, cmp = tmp_path / "rep", tmp_path / "cmp"
    own = [rep / "simple" / "summary.csv", Task("simple", "OptCMDP", 0, 3).csv_path(rep),
           Task("simple", "OptCMDP", 0, 3).checkpoint_path(rep),
           cmp / "episodes.csv", cmp / "runs" / "alwayssafe__shield-on__mixing-on__seed0.run"]
    foreign = [rep / "simple" / "notes.txt", cmp / "runs" / "ppo__shield-on__mixing-on__seed9.run"]
    _killed_while_writing(own + foreign)
    stale = sorted(tmp_path.rglob(".*.tmp"))
    assert len(stale) == len(own) + len(foreign)

    run_experiment(["simple"], seeds=1, episodes=3, workers=1, out_dir=rep, progress=False)
    run_compare("AlwaysSafe/Factored-v0", agents=("alwayssafe",), shields=(True,), seeds=1,
                episodes=3, out_dir=cmp, progress=False)
    # Only the temporaries of files these runs do not write are left (".<name>.<random>.tmp").
    left = {(p.parent, p.name[1:].rsplit(".", 2)[0]) for p in tmp_path.rglob(".*.tmp")}
    assert left == {(p.parent, p.name) for p in foreign}
    assert [tuple(r[c] for c in COLUMNS) for r in read_csv(own[1])]  # finished, readable
