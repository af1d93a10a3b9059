"""The ``armtrack`` command line (also ``python -m estimator``): one module per command group.

Exit status: 0 on success, 2 on bad input or usage (one line on stderr, no traceback), 1 on an
internal error. Modes are looked up in the registry, so a new mode needs no change here.
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
import traceback

from estimator.app.cli import calibration, devices, fusion, reports, sessions, tools
from estimator.app.cli.common import EXAMPLES, UsageError, _Help, _Parser

__all__ = ["main", "EXAMPLES", "UsageError"]

GROUPS = (fusion, sessions, calibration, devices, reports, tools)
_COMMANDS = {name: cmd for group in GROUPS for name, cmd in group.COMMANDS.items()}

# how `armtrack --help` lists the commands: by what a user is doing, the developers' tools last
HELP_SECTIONS = (
    ("try it", ("demo",)),
    (
        "sessions",
        ("new-session", "check", "simulate", "track", "import-xbus", "import-mocap", "datasets", "export"),
    ),
    ("fusing", ("replay", "replay-all", "evaluate", "orient", "sweep", "tune")),
    ("calibrating", ("calibrate", "calibrate-pose", "calibrate-setup")),
    ("devices", ("record", "live")),
    ("reports", ("report", "progress", "plot")),
    ("developer tools", ("bench", "cache", "emulate-imu")),
)


def _build_parser() -> argparse.ArgumentParser:
    """The parser: the global options, then each command group's commands."""
    p = _Parser(
        prog="armtrack",
        description="3D arm tracking from one upper-arm IMU and one camera.",
        formatter_class=_TopHelp,
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="compile afresh instead of loading compiled programs from the cache "
        "(`armtrack cache` shows where it is)",
    )
    sub = p.add_subparsers(
        dest="command",
        required=True,
        parser_class=_Parser,
        metavar="COMMAND",
        help="one of the commands below; `armtrack COMMAND --help` for its options and an example",
    )

    for group in GROUPS:
        group.add_parsers(sub)
    for name, parser in sub.choices.items():
        if not parser.epilog:
            parser.epilog = f"example: {EXAMPLES[name]}"
    p.epilog = _command_sections(sub)
    return p


def _command_sections(sub) -> str:
    """The commands listed once each, by :data:`HELP_SECTIONS` (argparse's own flat list, with the
    names also in braces, is emptied)."""
    helps = {a.dest: a.help for a in sub._choices_actions}
    listed = [name for _, names in HELP_SECTIONS for name in names]
    assert sorted(listed) == sorted(sub.choices), "every command in exactly one help section"
    width = max(map(len, listed)) + 4
    out = []
    for title, names in HELP_SECTIONS:
        out += ["", f"{title}:"] if out else [f"{title}:"]
        for name in names:
            lines = textwrap.wrap(helps[name], 96 - width)
            out.append(f"  {name:<{width - 2}}{lines[0]}")
            out += [" " * width + line for line in lines[1:]]
    sub._choices_actions.clear()
    return "\n".join(out)


class _TopHelp(_Help):
    """The top-level help: the command sections (the epilog) as they are laid out."""

    def _fill_text(self, text, width, indent):
        return "".join(indent + line for line in text.splitlines(keepends=True))


def main(argv: list[str] | None = None) -> int:
    """The command line. Arguments are parsed, and bad ones refused, before JAX is imported."""
    from estimator.app.runtime import configure_xla, disable_compilation_cache, enable_compilation_cache
    from estimator.modes import ModeParameterError, UnknownModeError
    from sensors.session import BadRowError, SessionError

    args = None
    argv = sys.argv[1:] if argv is None else argv
    if not argv:  # a bare `armtrack`: what it can do, not argparse's complaint
        _build_parser().print_help()
        return 0
    try:
        args = _build_parser().parse_args(argv)
        configure_xla()  # the application's process-wide XLA settings, before any JAX computation
        if args.no_cache:
            disable_compilation_cache()
        else:
            try:
                enable_compilation_cache()
            except ValueError as exc:  # a bad ARMTRACK_CACHE_MAX_MB
                raise UsageError(str(exc)) from None
        return _COMMANDS[args.command](args)
    except (UsageError, SessionError, UnknownModeError, ModeParameterError) as exc:
        hint = ""
        if isinstance(exc, BadRowError) and getattr(args, "on_bad_rows", None) == "error":
            hint = " (--on-bad-rows drop skips such rows and reports them)"
        print(f"armtrack: error: {exc}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("armtrack: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # internal error: say so in one line, details on request
        print(f"armtrack: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        if os.environ.get("ARMTRACK_DEBUG"):
            traceback.print_exc()
        else:
            print("armtrack: set ARMTRACK_DEBUG=1 for the traceback", file=sys.stderr)
        return 1
