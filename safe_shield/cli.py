"""The ``safe-shield`` command.

One function adds each subcommand to the parser (``_add_<name>``) and one runs it
(``_cmd_<name>``, stored as the parser's ``func``); :func:`build_parser` lists the subcommands.

- ``safe-shield reproduce {simple,factored,cliff,all}``: the paper's experiments (§5).
- ``safe-shield compare --env ID --agents ppo,dqn,alwayssafe --shield on,off``: agents with
  and without the shield (Stable-Baselines3 needs the ``sb3`` extra).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["build_parser", "main"]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _add_reproduce(subparsers: argparse._SubParsersAction) -> None:
    from .experiments.setups import SETUP_KEYS, SETUPS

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
    parser.add_argument("experiments", nargs="+", choices=[*SETUP_KEYS, "all"],
                        help="which experiment(s) to run; 'all' runs the three")
    parser.add_argument("--seeds", type=_positive_int, default=3,
                        help="number of seeds (runs 0..N-1) per agent (default: 3)")
    parser.add_argument("--episodes", type=_positive_int, default=None,
                        help=f"episodes K per run (default: the paper's K: {paper_k})")
    parser.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1,
                        help="local worker processes (default: the number of CPUs, "
                             f"{os.cpu_count()}); 1 runs in this process")
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help="output folder (default: results)")
    parser.add_argument("--preset", choices=("paper", "bernstein"), default="paper",
                        help="confidence set of the learners (default: paper)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="run tasks on a local process pool or on Ray (default: local)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address to join (default: start a local Ray)")
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="do not show the progress bar")
    parser.set_defaults(func=_cmd_reproduce)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiments import format_summary, get_setup, run_experiment
    from .experiments.setups import SETUP_KEYS

    keys = list(SETUP_KEYS) if "all" in args.experiments else list(
        dict.fromkeys(args.experiments))
    if args.address is not None and args.backend != "ray":
        print("safe-shield: --address needs --backend ray", file=sys.stderr)
        return 2
    summaries = run_experiment(keys, seeds=args.seeds, episodes=args.episodes,
                               workers=args.workers, out_dir=args.out, backend=args.backend,
                               address=args.address, progress=args.progress,
                               preset=args.preset)
    for key, summary in summaries.items():
        setup = get_setup(key)
        print()
        print(format_summary(summary, title=f"{setup.title} ({setup.env_id}), "
                                             f"preset {args.preset}"))
        print(f"results: {args.out / key}/{{episodes.csv,summary.csv,figure.png}}")
    return 0


def _add_compare(subparsers: argparse._SubParsersAction) -> None:
    from .experiments.compare import add_compare_parser

    add_compare_parser(subparsers)


_SUBCOMMANDS = (_add_reproduce, _add_compare)


def build_parser() -> argparse.ArgumentParser:
    """The ``safe-shield`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="safe-shield",
        description="Safe reinforcement learning with the AlwaysSafe shield (AAMAS 2021).",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``safe-shield`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
