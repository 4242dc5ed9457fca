"""The ``safe-shield`` command, the whole command-line front end of the experiment layer.

One function adds each subcommand to the parser (``_add_<name>``) and one runs it
(``_cmd_<name>``, stored as the parser's ``func``); :func:`build_parser` lists the subcommands.
Every list of choices comes from its registry: the setups (``SETUP_KEYS``), the confidence
presets (:class:`~safe_shield.config.Preset`), the executors (``EXECUTORS``), the comparison's
agents (``compare.AGENTS``) and the shield's fallbacks (``FALLBACKS``).

- ``safe-shield reproduce {simple,factored,cliff,all}``: the paper's experiments (§5).
- ``safe-shield compare --env ID --agents ppo,dqn,alwayssafe --shield on,off``: agents with
  and without the shield (Stable-Baselines3 needs the ``sb3`` extra); ``--mixing on,off``.
- Both take ``--setup module:function [--setup-arg key=value ...]``: the user's own problem
  (:mod:`safe_shield.experiments.user_setup`) instead of an env id or the paper's setups.

Mistakes a user meets first (an output folder that cannot be written, an env without a true
CMDP, a bad option) end with one line on stderr naming the problem and the fix, exit status 2.
Ctrl-C (SIGINT) and SIGTERM stop a run within a second or two, worker processes and LP
solves included, with one line saying how to resume; exit status 130 and 143 (128 + the
signal number, as a shell reports a process killed by it). A full disk ends in one line naming
the file that did not fit, the space it needs and how to resume, exit status 1. Standard
output never fails on a path the terminal's encoding cannot show: such characters print as
backslash escapes.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import gymnasium as gym

from . import __version__
from .config import DEFAULT_CONFIDENCE, Preset
from .errors import DamagedFileError, DiskFullError, ResultsMismatchError, Terminated
from .experiments.builders import FALLBACKS
from .experiments.compare import AGENTS, run_compare
from .experiments.compare_results import format_compare
from .experiments.executors import EXECUTORS
from .experiments.runner import run_experiment
from .experiments.setups import SETUP_KEYS, SETUPS, get_setup
from .experiments.summary import format_summary
from .experiments.user_setup import SetupError, parse_setup_args

__all__ = ["build_parser", "main"]

_PRESETS = [p.value for p in Preset]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _choice_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A type for comma-separated values, each one of ``choices``."""
    def parse(text: str) -> list[str]:
        values = [part.strip() for part in text.split(",") if part.strip()]
        unknown = [v for v in values if v not in choices]
        if unknown or not values:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated values from {','.join(choices)}, got {text!r}")
        return values
    return parse


_SHIELD_WORDS = {"on": True, "off": False, "true": True, "false": False, "1": True, "0": False}


def _shield_list(text: str) -> list[bool]:
    return [_SHIELD_WORDS[w.lower()] for w in _choice_list(list(_SHIELD_WORDS))(text.lower())]


def _add_executor_options(parser: argparse.ArgumentParser, workers: int, unit: str) -> None:
    parser.add_argument("--workers", type=_positive_int, default=workers,
                        help=f"local worker processes running {unit} in parallel (default: "
                             f"{workers}); 1 runs in this process")
    parser.add_argument("--backend", choices=EXECUTORS, default=EXECUTORS[0],
                        help=f"run {unit} on a local process pool or on Ray "
                             "(default: %(default)s)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address to join (default: start a local Ray)")
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="do not show the progress bar")


def _fail(message: str) -> int:
    """Print ``safe-shield: message`` on stderr; the exit status of a usage error."""
    print(f"safe-shield: {message}", file=sys.stderr)
    return 2


def _address_without_ray(args: argparse.Namespace) -> bool:
    if args.address is not None and args.backend != "ray":
        _fail("--address needs --backend ray")
        return True
    return False


def _unwritable(folder: Path) -> str | None:
    """Why ``folder`` cannot take the results (checked before any work), or None.

    Creates the folder, as the run would.
    """
    if folder.exists() and not folder.is_dir():
        return f"--out {folder} is a file, not a folder; choose a folder"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        return f"cannot write to --out {folder} ({reason}); choose a folder you can write to"
    return None


def _without_true_cmdp(env_id: str) -> str | None:
    """Why ``compare`` cannot run on ``env_id`` (not registered, or no true CMDP), or None."""
    try:
        env = gym.make(env_id)
    except (gym.error.Error, ImportError) as error:
        return f"cannot make --env {env_id}: {error}; choose a registered gymnasium id"
    try:
        known = getattr(env.unwrapped, "cmdp", None) is not None
    finally:
        env.close()
    if not known:
        return (f"compare needs an env with a known true CMDP to evaluate the policies "
                f"exactly (an AlwaysSafe/* env), and --env {env_id} has none; for your own "
                f"env write a setup and pass --setup module:function (the shipped ones cover "
                f"FrozenLake, CliffWalking and Taxi, e.g. --setup "
                f"safe_shield.experiments.toy_text:frozenlake4x4)")
    return None


_COMPARE_ENV = "AlwaysSafe/Factored-v0"


def _add_setup_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--setup", default=None, metavar="MODULE:FUNCTION",
                        help="a user setup: a function returning a UserSetup (env, abstract "
                             "model, true CMDP or None), e.g. "
                             "safe_shield.experiments.toy_text:frozenlake8x8")
    parser.add_argument("--setup-arg", dest="setup_arg", action="append", default=[],
                        type=_setup_arg, metavar="KEY=VALUE",
                        help="keyword argument of the setup function (repeatable; ints, "
                             "floats and true/false are parsed), e.g. horizon=50")


def _setup_arg(text: str) -> str:
    """One ``key=value`` (checked here; values parsed with the others)."""
    try:
        parse_setup_args([text])
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def _setup_kwargs(args: argparse.Namespace) -> dict[str, object] | None:
    """The setup's keyword arguments, or None (after a message) when a key repeats."""
    try:
        return parse_setup_args(args.setup_arg)
    except ValueError as error:
        print(f"safe-shield: {error}", file=sys.stderr)
        return None


def _experiment(text: str) -> str:
    if text not in (*SETUP_KEYS, "all"):
        raise argparse.ArgumentTypeError(
            f"invalid choice: {text!r} (choose from {', '.join([*SETUP_KEYS, 'all'])})")
    return text


def _add_reproduce(subparsers: argparse._SubParsersAction) -> None:
    paper_k = ", ".join(f"{k} {s.episodes}" for k, s in SETUPS.items())
    parser = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments (Figure 3) and write CSVs and figures",
        description=(
            "Run every agent of the chosen experiments for N seeds and write, per experiment, "
            "OUT/<experiment>/episodes.csv (exact expected cost and value of each episode's "
            "policy), summary.csv and figure.png. Finished runs are skipped and interrupted "
            "ones resume from their checkpoint, so the same command continues a stopped "
            "reproduction; identical seeds give identical episodes.csv files."
        ),
    )
    # No `choices`: argparse checks an empty "*" list against them (--setup needs none).
    parser.add_argument("experiments", nargs="*", type=_experiment,
                        metavar="{" + ",".join([*SETUP_KEYS, "all"]) + "}",
                        help="which experiment(s) to run; 'all' runs the three (or none, "
                             "with --setup)")
    _add_setup_options(parser)
    parser.add_argument("--seeds", type=_positive_int, default=3,
                        help="number of seeds (runs 0..N-1) per agent (default: 3)")
    parser.add_argument("--episodes", type=_positive_int, default=None,
                        help=f"episodes K per run (default: the paper's K: {paper_k})")
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help="output folder (default: results)")
    parser.add_argument("--preset", choices=_PRESETS, default=DEFAULT_CONFIDENCE.preset.value,
                        help="confidence set of the learners, planned over K episodes "
                             "(default: %(default)s; the paper's experiments used 'paper', "
                             "which is not a valid confidence set)")
    _add_executor_options(parser, os.cpu_count() or 1, "tasks")
    parser.set_defaults(func=_cmd_reproduce, parser=parser,
                        resume="finished tasks are kept and the others resume from their last "
                               "checkpoint: re-run the same command to continue")


def _cmd_reproduce(args: argparse.Namespace) -> int:
    if bool(args.experiments) == (args.setup is not None):
        args.parser.error("name the experiments to run, or give --setup (not both)")
    if args.setup is not None and args.episodes is None:
        args.parser.error("--setup needs --episodes (a user setup has no paper K)")
    keys = list(SETUP_KEYS) if "all" in args.experiments else list(
        dict.fromkeys(args.experiments))
    if _address_without_ray(args):
        return 2
    problem = _unwritable(args.out)
    if problem:
        return _fail(problem)
    setup_args = _setup_kwargs(args)
    if setup_args is None:
        return 2
    summaries = run_experiment(keys, seeds=args.seeds, episodes=args.episodes,
                               workers=args.workers, out_dir=args.out, backend=args.backend,
                               address=args.address, progress=args.progress,
                               confidence=DEFAULT_CONFIDENCE.replace(preset=args.preset),
                               user_setup=args.setup, setup_args=setup_args)
    for key, summary in summaries.items():
        title = f"{get_setup(key).title} ({get_setup(key).env_id})" if args.setup is None \
            else f"user setup {args.setup}"
        print()
        print(format_summary(summary, title=f"{title}, preset {args.preset}"))
        print(f"results: {args.out / key}/{{episodes.csv,summary.csv,figure.png}}")
    return 0


def _add_compare(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "compare", help="shielded vs unshielded SB3 agents and AlwaysSafe on one env",
        description="Train each agent with and without the shield and count the episodes "
                    "whose executed policy's exact expected cost exceeds the bound.")
    parser.add_argument("--env", default=None,
                        help=f"gymnasium id of an env with a true CMDP and an abstract model "
                             f"(default: {_COMPARE_ENV}); other envs need --setup")
    _add_setup_options(parser)
    parser.add_argument("--agents", type=_choice_list(AGENTS),
                        default=["ppo", "dqn", "alwayssafe"],
                        help=f"comma-separated, from {','.join(AGENTS)} "
                             "(default: ppo,dqn,alwayssafe)")
    parser.add_argument("--shield", type=_shield_list, default=[True, False],
                        help="comma-separated on/off (default: on,off)")
    parser.add_argument("--mixing", type=_shield_list, default=[True],
                        help="comma-separated on/off: let the shield mix an uncertified "
                             "policy with π_A (shielded configurations only; default: on, "
                             "as SafeWrapper)")
    parser.add_argument("--masking", type=_shield_list, default=[False],
                        help="comma-separated on/off: keep an uncertified policy to "
                             "certified action sets, every step (shielded configurations "
                             "only; it takes the place of mixing; default: off, as "
                             "SafeWrapper)")
    parser.add_argument("--seeds", type=_positive_int, default=5,
                        help="seeds 0..N-1 (default: 5)")
    parser.add_argument("--episodes", type=_positive_int, default=200,
                        help="episodes per configuration (default: 200)")
    parser.add_argument("--out", type=Path, default=Path("results/compare"),
                        help="output directory (default: %(default)s)")
    parser.add_argument("--preset", choices=_PRESETS, default=DEFAULT_CONFIDENCE.preset.value,
                        help="confidence set of the shield and AlwaysSafe, planned over the "
                             "episodes (default: %(default)s)")
    parser.add_argument("--fallback", choices=FALLBACKS, default="least-cost",
                        help="the shield's π_A for SB3 agents: the model's fixed least-cost "
                             "policy (as SafeWrapper; it leaves mixing room), or LP4's π_A "
                             "re-planned on the shield's data (optimistic; it spends the "
                             "whole budget, so nothing is mixed) (default: %(default)s)")
    _add_executor_options(parser, 1, "configurations")
    parser.set_defaults(func=_cmd_compare, resume="finished tasks are kept: re-run the same "
                        "command to resume")


def _cmd_compare(args: argparse.Namespace) -> int:
    if _address_without_ray(args):
        return 2
    if args.setup is not None and args.env is not None:
        return _fail("give --env or --setup, not both")
    setup_args = _setup_kwargs(args)
    if setup_args is None:
        return 2
    problem = (None if args.setup is not None
               else _without_true_cmdp(args.env or _COMPARE_ENV)) or _unwritable(args.out)
    if problem:
        return _fail(problem)
    runs = run_compare(args.env or _COMPARE_ENV, agents=tuple(args.agents),
                       shields=tuple(args.shield), mixings=tuple(args.mixing),
                       maskings=tuple(args.masking),
                       setup=args.setup, setup_args=setup_args,
                       seeds=args.seeds, episodes=args.episodes, out_dir=args.out,
                       confidence=DEFAULT_CONFIDENCE.replace(preset=args.preset),
                       fallback=args.fallback, backend=args.backend, workers=args.workers,
                       address=args.address, progress=args.progress)
    print(format_compare(runs))
    print(f"wrote {args.out / 'summary.csv'}, episodes.csv, expected_cost.png and "
          "expected_value.png")
    return 0


_SUBCOMMANDS = (_add_reproduce, _add_compare)


def build_parser() -> argparse.ArgumentParser:
    """The ``safe-shield`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="safe-shield",
        description="Safe reinforcement learning with the AlwaysSafe shield (AAMAS 2021).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(subparsers)
    return parser


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def _sigterm_as_exception() -> Iterator[None]:
    """Turn SIGTERM into :class:`~safe_shield.errors.Terminated` while the command runs, so
    that it cleans up (workers, solves) as Ctrl-C does instead of dying on the spot. An
    ignored SIGTERM stays ignored."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) is signal.SIG_IGN:
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _safe_stdout() -> None:
    """Print what the terminal's encoding cannot show as backslash escapes, not a crash at
    the last line of a finished run (a non-ASCII --out under LANG=C)."""
    reconfigure = getattr(sys.stdout, "reconfigure", None)
    if reconfigure is not None:
        with contextlib.suppress(ValueError, OSError):
            reconfigure(errors="backslashreplace")


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``safe-shield`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    _safe_stdout()
    args = build_parser().parse_args(argv)
    with _sigterm_as_exception():
        try:
            return int(args.func(args))
        except KeyboardInterrupt as stop:
            signum = getattr(stop, "signum", signal.SIGINT)
            name = signal.Signals(signum).name
            print(f"safe-shield: stopped by {name}; {args.resume}", file=sys.stderr)
            return 128 + int(signum)
        except (SetupError, ResultsMismatchError) as mistake:  # the user's: one line, exit 2
            print(f"safe-shield: {mistake}", file=sys.stderr)
            return 2
        except DamagedFileError as damaged:  # one line per damaged file, with what to do
            print(f"safe-shield: {damaged}", file=sys.stderr)
            return 1
        except DiskFullError as full:  # one line: the file, the space it needs, how to go on
            print(f"safe-shield: {full.path}: {full.reason}; free some space, then "
                  f"{args.resume}", file=sys.stderr)
            return 1


if __name__ == "__main__":
    sys.exit(main())
