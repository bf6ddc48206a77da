"""Command line interface: ``kornia-lk {align,basin,mosaic,select,track,train} ... [options]``.

Each subcommand is one module of this package with ``add_parser(subparsers)`` and ``run(args) -> int``
(:mod:`~kornia_lk.cli.align`, :mod:`~kornia_lk.cli.basin`, :mod:`~kornia_lk.cli.mosaic`,
:mod:`~kornia_lk.cli.select`: score channels and write the selection that the other three read with
``--channels FILE``, :mod:`~kornia_lk.cli.track`: follow a plane through a sequence, :mod:`~kornia_lk.cli.train`:
fine-tune a pyramid, its options parsed by LightningCLI); what they share is in :mod:`~kornia_lk.cli.common`
(:func:`~kornia_lk.cli.common.add_command` builds each subcommand's parser, whose ``--help`` shows the defaults),
the feature and ``--channels`` options in :mod:`~kornia_lk.cli.features`. User errors (missing or unreadable files,
bad option values, frames of different sizes where a command needs one size, an unavailable device, an output
that is one of the inputs, weights that cannot be had) print a single line ``kornia-lk: error: ...`` to stderr and
exit with status 2; Ctrl-C exits with 130. Nothing in the library imports this package.
"""

from __future__ import annotations

import argparse
import sys

from kornia_lk import __version__
from kornia_lk.cli import align, basin, mosaic, select, track, train
from kornia_lk.cli.common import EXIT_USAGE, PROG, CliError, Parser
from kornia_lk.weights import WeightsUnavailableError

__all__ = ["CliError", "build_parser", "main"]

#: The subcommands, in the order ``--help`` lists them.
COMMANDS = (align, basin, mosaic, select, track, train)


def build_parser() -> argparse.ArgumentParser:
    """The ``kornia-lk`` argument parser with one subparser per subcommand."""
    parser = Parser(prog=PROG, description="Robust dense image alignment (inverse-compositional Lucas-Kanade).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in COMMANDS:
        command.add_parser(subparsers)
    return parser


def _error(message: str) -> int:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        Exit status: 0 on success, 2 on a user error (reported as one line on stderr), 130 when interrupted.
    """
    arguments = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    try:
        if arguments[:1] == ["train"]:  # LightningCLI parses the rest
            return train.main(arguments[1:])
    except (CliError, ValueError) as error:
        return _error(str(error))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    try:
        args = parser.parse_args(arguments)
    except CliError as error:
        return _error(str(error))
    except SystemExit as done:  # --help, --version
        return done.code if isinstance(done.code, int) else 0
    try:
        return args.handler(args)
    except (CliError, ValueError, WeightsUnavailableError) as error:
        return _error(str(error))
    except OSError as error:  # a file system error no check could foresee (a full disk, a vanished folder)
        if error.filename is not None and error.strerror:
            return _error(f"{error.filename}: {error.strerror}")
        return _error(str(error))
    except KeyboardInterrupt:  # the commands report what they kept; this is the fallback outside their loops
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
