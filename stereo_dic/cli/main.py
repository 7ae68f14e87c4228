"""The ``stereo-dic`` command: one sub-command per job, each in its own module.

Every sub-command lives in ``stereo_dic/cli/cmd_<name>.py`` and provides
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their
command runs, so ``stereo-dic --help`` stays fast. Errors of stereo_dic (``StereoDicError``) and
plain OS errors end the command with one line on stderr and a non-zero exit status.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from stereo_dic import __version__
from stereo_dic.errors import StereoDicError

# name -> one-line help; the module is stereo_dic.cli.cmd_<name with - as _>
COMMANDS: dict[str, str] = {
    "calibrate": "calibrate the stereo pair from a bag of target views",
    "process": "run the node graph over a test bag and write results and a summary",
    "images-to-bag": "turn folders of image sequences into an input bag",
    "make-bag": "write a synthetic stereo bag with its ground truth",
    "play": "publish a bag's topics live, with their original timing",
    "run": "start the whole node graph for live cameras",
    "report": "write an HTML page with maps and curves of a processed run",
    "export": "write CSV, VTK or NPZ files from a processed run",
    "pattern-check": "rate a speckle pattern and recommend a subset size",
    "demo": "calibrate and process the bundled demo bags (what `make demo` runs)",
}

EXIT_ERROR = 1
EXIT_USAGE = 2


def _module(name: str):
    return importlib.import_module(f"stereo_dic.cli.cmd_{name.replace('-', '_')}")


def build_parser(with_commands: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stereo-dic", description="Online stereo digital image correlation for ROS 2.")
    parser.add_argument("--version", action="version", version=f"stereo-dic {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if with_commands is None or name in with_commands:
            _module(name).add_arguments(p)
    return parser


def _interruptible() -> None:
    """Ctrl-C (SIGINT) stops a command even when it was started with SIGINT ignored, as a
    non-interactive shell starts its background jobs: Python leaves an ignored SIGINT
    ignored, and `process` would then run to the end and exit 0 (the node processes do the
    same in nodes/stopping.py)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    _interruptible()
    # Only the named command's module is imported; its parser is the one that matters.
    chosen = [a for a in argv if a in COMMANDS][:1]
    parser = build_parser(chosen if chosen else [])
    args = parser.parse_args(argv)
    try:
        return int(_module(args.command).run(args) or 0)
    except KeyboardInterrupt:
        print("stereo-dic: interrupted", file=sys.stderr)
        return 130
    except (StereoDicError, OSError) as exc:
        print(f"stereo-dic {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
