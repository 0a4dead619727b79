"""Command-line entry point: ``python -m hpgm_ros <command> [options]``.

Each command lives in its own module, under :mod:`hpgm_ros.commands` for the offline ones and
under :mod:`hpgm_ros.nodes` for those that talk to a ROS graph (demo, echo, bag, and the ROS
executables), and is imported only when used, so ``scenario`` never pays for the ROS 2 client
library.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

#: command name -> (module, one-line help). Modules define add_arguments(parser) and run(args).
COMMANDS: dict[str, tuple[str, str]] = {
    "scenario": ("hpgm_ros.commands.scenario", "build a paper scenario (truth + observations) and print it"),
    "bench": ("hpgm_ros.commands.bench", "benchmarks (propagation, clustering, updates, full pass)"),
    "warmup": ("hpgm_ros.commands.warmup", "compile (or load) the default propagator's numba kernel; the install step runs it"),
    "experiment": ("hpgm_ros.commands.experiment", "run one filter method on one scenario offline"),
    "reproduce": ("hpgm_ros.commands.reproduce", "reproduce the paper's section 5"),
    "study": ("hpgm_ros.commands.study", "scenario x method x particles x seeds grid on Dask (local cluster or scheduler)"),
    "track": ("hpgm_ros.commands.track", "track one object offline over TDM/ADES files; write OEM (+ OPM, mixture JSON)"),
    "report": ("hpgm_ros.commands.report", "a self-contained HTML report (plotly) of experiment / track / study JSON"),
    "tdm": ("hpgm_ros.nodes.tdm", "tdm write: a scenario as a CCSDS TDM; tdm play: publish a file's observations (ROS)"),
    "demo": ("hpgm_ros.nodes.demo", "run the three ROS 2 nodes on a scenario and print each update"),
    "echo": ("hpgm_ros.nodes.echo", "print posterior summaries like 'ros2 topic echo'"),
    "bag": ("hpgm_ros.nodes.bag", "record, play or inspect rosbag2 files of the hpgm topics (no ros2 CLI needed)"),
}

#: ROS executables, also reachable as ``python -m hpgm_ros <exe> [--ros-args ...]``.
NODE_EXECUTABLES: dict[str, str] = {
    "telescope_sim": "hpgm_ros.nodes.telescope_sim",
    "tracker": "hpgm_ros.nodes.tracker",
    "characteristics": "hpgm_ros.nodes.characteristics",
    "catalog": "hpgm_ros.nodes.catalog",
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in NODE_EXECUTABLES:
        module = importlib.import_module(NODE_EXECUTABLES[argv[0]])
        return int(module.main([argv[0], *argv[1:]]) or 0)

    parser = argparse.ArgumentParser(prog="python -m hpgm_ros", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module_name, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    for name in NODE_EXECUTABLES:
        sub.add_parser(name, help=f"ROS 2 node (same as 'ros2 run hpgm_ros {name}')", add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.error(f"unknown command {argv[0]!r}; choose one of {', '.join([*COMMANDS, *NODE_EXECUTABLES])}")
        parser.print_help()
        return 0 if argv else 2

    name = argv[0]
    module_name, help_text = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            print(f"python -m hpgm_ros: command {name!r} is not implemented yet", file=sys.stderr)
            return 2
        raise
    cmd_parser = argparse.ArgumentParser(prog=f"python -m hpgm_ros {name}", description=help_text)
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(argv[1:])
    if getattr(args, "blas_threads", None) is not None:   # commands with --blas-threads (hpgm_ros.threads)
        from hpgm_ros.threads import limit_threads
        limit_threads(args.blas_threads, getattr(args, "propagator_threads", None))
    return int(module.run(args) or 0)
