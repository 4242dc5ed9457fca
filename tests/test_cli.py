"""The ``safe-shield`` command line: help, argument checking, and ``reproduce`` end to end."""

from __future__ import annotations

import importlib.metadata
import inspect
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import safe_shield
from safe_shield import SafeWrapper
from safe_shield.agents import AGENT_NAMES
from safe_shield.cli import build_parser, main
from safe_shield.experiments import COLUMNS, read_csv


@pytest.mark.parametrize("argv", [["--help"], ["reproduce", "--help"], ["compare", "--help"]])
def test_help_exits_zero(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert argv[0] in out or argv[0] == "--help"
    if argv[0] == "reproduce":
        for option in ("--seeds", "--episodes", "--workers", "--out", "--preset", "--backend",
                       "--address", "--no-progress", "--setup", "--setup-arg"):
            assert option in out
    if argv[0] == "compare":
        for option in ("--env", "--setup", "--setup-arg", "--mixing", "--shield", "--agents"):
            assert option in out


def test_console_script_help() -> None:
    exe = shutil.which("safe-shield")
    command = [exe] if exe else [sys.executable, "-m", "safe_shield.cli"]
    done = subprocess.run([*command, "reproduce", "--help"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert "simple" in done.stdout and "factored" in done.stdout and "cliff" in done.stdout


def test_version_and_python_dash_m() -> None:
    done = subprocess.run([sys.executable, "-m", "safe_shield", "--version"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"safe-shield {importlib.metadata.version('safe-shield')}"
    done = subprocess.run([sys.executable, "-m", "safe_shield", "compare", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--setup" in done.stdout


@pytest.mark.parametrize("argv", [[], ["reproduce"], ["reproduce", "nope"],
                                  ["reproduce", "simple", "--seeds", "0"],
                                  ["reproduce", "simple", "--preset", "hoeffding"],
                                  ["reproduce", "simple", "--backend", "dask"],
                                  ["compare", "--fallback", "nope"],
                                  ["compare", "--shield", "maybe"],
                                  ["compare", "--mixing", "sometimes"],
                                  ["compare", "--setup-arg", "horizon"],
                                  ["reproduce", "simple", "--setup", "m:f", "--episodes", "2"],
                                  ["reproduce", "--setup", "m:f"],
                                  ["compare", "--preset", "hoeffding"]])
def test_bad_arguments_exit_two(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_defaults() -> None:
    args = build_parser().parse_args(["reproduce", "all"])
    assert (args.seeds, args.episodes, args.out, args.preset, args.backend, args.address,
            args.progress, args.setup, args.setup_arg) == \
        (3, None, Path("results"), "kl", "local", None, True, None, [])
    assert args.workers >= 1
    args = build_parser().parse_args(["compare"])
    assert (args.env, args.setup, args.setup_arg, args.mixing, args.shield) == \
        (None, None, [], [True], [True, False])
    # compare's shields are built as SafeWrapper builds them by default
    wrapper = inspect.signature(SafeWrapper).parameters
    assert args.mixing == [wrapper["mixing"].default]
    assert args.fallback == wrapper["fallback"].default


def test_address_needs_ray(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "simple", "--address", "auto", "--out", str(tmp_path)]) == 2
    assert "--backend ray" in capsys.readouterr().err


def test_main_gives_back_the_sigterm_handler(tmp_path: Path) -> None:
    # main() turns SIGTERM into an exception while a command runs, and only then.
    before = signal.getsignal(signal.SIGTERM)
    assert main(["reproduce", "simple", "--address", "auto", "--out", str(tmp_path)]) == 2
    assert signal.getsignal(signal.SIGTERM) is before


def test_reproduce_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["reproduce", "simple", "--seeds", "2", "--episodes", "10", "--workers", "1",
            "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("agent"))
    assert [line.split()[0] for line in lines[header + 2: header + 2 + len(AGENT_NAMES)]] == \
        list(AGENT_NAMES)
    assert "Simple CMDP" in out and str(tmp_path / "simple") in out
    rows = read_csv(tmp_path / "simple" / "episodes.csv")
    assert len(rows) == len(AGENT_NAMES) * 2 * 10 and tuple(rows[0]) == COLUMNS
    for name in ("summary.csv", "figure.png"):
        assert (tmp_path / "simple" / name).is_file()
    first = (tmp_path / "simple" / "episodes.csv").read_bytes()
    # Running it again reuses the finished runs and rewrites the same file.
    assert main(argv) == 0
    assert (tmp_path / "simple" / "episodes.csv").read_bytes() == first


def test_the_version_is_written_once_in_pyproject() -> None:
    root = Path(__file__).resolve().parents[1]
    (written,) = re.findall(r'^version = "([^"]+)"$', (root / "pyproject.toml").read_text(),
                            flags=re.MULTILINE)
    assert safe_shield.__version__ == importlib.metadata.version("safe-shield") == written


@pytest.mark.parametrize("setup", [["--setup", "nomodule:f"],
                                   ["--setup", "safe_shield.experiments.toy_text:nofunction"],
                                   ["--setup", "safe_shield.experiments.toy_text:TAXI_DANGER"],
                                   ["--setup", "safe_shield.experiments.toy_text:taxi",
                                    "--setup-arg", "nokey=1"]])
def test_a_bad_setup_is_one_line_and_exit_two(setup: list[str], tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "safe_shield", "compare", *setup,
                           "--episodes", "2", "--seeds", "1", "--agents", "ppo",
                           "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("safe-shield: setup ")


def test_an_out_folder_of_another_configuration_is_one_line_and_exit_two(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    common = ["compare", "--env", "AlwaysSafe/Simple-v0", "--agents", "alwayssafe", "--seeds",
              "1", "--out", str(out), "--no-progress"]
    assert main([*common, "--episodes", "2"]) == 0
    # Without the bar, one line per finished configuration (shielded and unshielded here).
    finished = [line for line in capsys.readouterr().err.splitlines()
                if line.startswith("finished ")]
    assert len(finished) == 2 and all("violations, final value" in line for line in finished)
    assert main([*common, "--episodes", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another configuration" in err[0]
