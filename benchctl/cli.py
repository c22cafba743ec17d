"""The ``benchctl`` command line: a table of commands, each imported only when it is run.

A command is a module (or an object in one) with two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...        # exit status

and one line in ``COMMANDS`` below: ``Command(name, "package.module[:object]", summary)``.
``benchctl --help`` lists the summaries without importing any command, so heavy imports
(torch, cv2, matplotlib, scipy) stay out of it; only the chosen command's module is imported.

A command reports an expected failure by raising: ``ValueError`` (bad input, usage or config:
exit 2; ``ConfigError`` and ``UnitError`` are ValueErrors), ``FileNotFoundError``,
``UnknownDriverError``, or an output that exists or is a folder (exit 2), an ``OSError``,
``DriverLoadError`` or a ``RuntimeError`` defined in benchctl's packages, such as
``DeviceError`` (exit 1). Each becomes one line, ``benchctl: error: ...``, with no traceback;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from dataclasses import dataclass

from benchctl import __version__

OUR_PACKAGES = ("benchctl", "drivers", "calib", "sessions")


@dataclass(frozen=True)
class Command:
    name: str
    target: str  # "module" or "module:object" providing add_arguments(parser) and run(args)
    summary: str

    def load(self):
        module, _, attr = self.target.partition(":")
        loaded = importlib.import_module(module)
        return getattr(loaded, attr) if attr else loaded


COMMANDS: list[Command] = [
    Command("drivers", "benchctl.cli:DriversCommand", "list the installed device drivers, or check a bench's devices"),
    Command("config", "benchctl.cli:ConfigCommand", "check a bench config or print it with its defaults"),
    Command("simulate", "benchctl.simulate", "one turbulent frame through the model PyWFS and science camera, as PNGs"),
    Command("calibrate", "benchctl.calibrate", "dark, reference, pupil registration and push-pull interaction matrix"),
    Command("close-loop", "benchctl.close_loop", "closed loop on the bench, recorded as an MCAP session"),
    Command("replay", "benchctl.replay", "summary of a recorded session, and its figures with --plots"),
    Command("sessions", "benchctl.sessions_cmd", "list recorded sessions or compare several in one table"),
    Command("dataset", "benchctl.dataset", "write the fixed, seeded held-out set of WFS frames and modal labels"),
    Command("train", "benchctl.train", "train the network estimator (GCViT) on the simulated optics, resumable"),
    Command(
        "evaluate", "benchctl.evaluate", "the paper's Table 1: networks and linear reconstructors on the held-out set"
    ),
]


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line (`benchctl: error: ...`) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"benchctl: error: {message}; see '{self.prog} --help'\n")


# -- built-in commands ---------------------------------------------------------------------


class DriversCommand:
    """``benchctl drivers list``: each installed driver's name, kind, distribution and summary."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
        actions.add_parser(
            "list",
            help="list installed drivers (imports each, opens none)",
            description="List the drivers installed in entry-point group benchctl.drivers.",
        )
        from benchctl import drivers_check

        drivers_check.add_arguments(
            actions.add_parser("check", help=drivers_check.SUMMARY, description=drivers_check.DESCRIPTION)
        )

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        from drivers import registry

        if args.action == "check":
            from benchctl import drivers_check

            return drivers_check.run(args)

        rows, broken = [("NAME", "KIND", "DISTRIBUTION", "SUMMARY")], 0
        for name, info in registry.available().items():
            try:
                cls = registry.load(name)
                rows.append((name, cls.kind, info.distribution, cls.summary))
            except registry.DriverLoadError as exc:
                broken += 1
                rows.append((name, "?", info.distribution, f"BROKEN: {exc}"))
        if len(rows) == 1:
            print(
                "benchctl: error: no drivers installed; install benchctl (pip install -e .) for the simulated ones",
                file=sys.stderr,
            )
            return 1
        widths = [max(len(row[i]) for row in rows) for i in range(3)]
        for row in rows:
            print("  ".join(cell.ljust(width) for cell, width in zip(row[:3], widths, strict=True)) + "  " + row[3])
        return 1 if broken else 0


class ConfigCommand:
    """``benchctl config validate FILE`` and ``benchctl config show [FILE]``."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
        validate = actions.add_parser(
            "validate",
            help="check a bench config without opening any device",
            description="Check a bench config, its drivers' settings and its simulation section; no device is opened.",
        )
        validate.add_argument("file", metavar="FILE", help="bench config (.yaml)")
        validate.add_argument(
            "--away",
            action="store_true",
            help="away from the bench's computer: do not require the files and folders the config names "
            "(SDK, LUT, PSF) to exist here",
        )
        show = actions.add_parser(
            "show",
            help="print a bench config as YAML with every default filled in",
            description="Print the validated config as YAML, defaults filled in and paths resolved.",
        )
        show.add_argument("file", metavar="FILE", nargs="?", help="bench config (default: the packaged sim.yaml)")

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        import yaml

        from benchctl.config import ConfigError, load_config, missing_files

        loaded = load_config(args.file)
        if args.action == "validate":
            # Checking is this command's job: what other commands only warn about fails it.
            problems = list(loaded.warnings) + ([] if args.away else missing_files(loaded))
            if problems:
                more = f" [and {len(problems) - 1} more problem(s)]" if len(problems) > 1 else ""
                raise ConfigError(problems[0] + more)
        for warning in loaded.warnings:
            print(f"benchctl: warning: {warning}", file=sys.stderr)
        if args.action == "show":
            print(f"# {loaded.source}, validated; config hash {loaded.hash}")
            print(yaml.safe_dump(loaded.config.model_dump(mode="json"), sort_keys=False, allow_unicode=True), end="")
        else:
            config = loaded.config
            print(f"{loaded.source}: ok: bench {config.name!r}, preset {config.preset}, hash {loaded.hash[:12]}")
        return 0


# -- entry point ---------------------------------------------------------------------------


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, Command | None]:
    """The parser, with the arguments of the command named in ``argv`` (if any) added."""
    parser = _Parser(prog="benchctl", description="Control a pyramid-WFS adaptive-optics bench or its simulated twin.")
    parser.add_argument("--version", action="version", version=f"benchctl {__version__}")
    parser.add_argument("--traceback", action="store_true", help="show the Python traceback of expected errors too")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    # The first word that is not an option names the command: the top level has no valued options.
    word = next((a for a in argv if not a.startswith("-")), None)
    chosen = None
    for command in COMMANDS:
        sub = commands.add_parser(command.name, help=command.summary, description=command.summary)
        if command.name == word:
            command.load().add_arguments(sub)
            chosen = command
    return parser, chosen


def _exit_status(exc: BaseException) -> int | None:
    """2 for bad input, 1 for a failure while running, None for a bug (see the module docstring)."""
    from drivers.registry import DriverLoadError, UnknownDriverError

    if isinstance(
        exc, (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, UnknownDriverError)
    ):
        return 2
    ours = type(exc).__module__.split(".")[0] in OUR_PACKAGES
    if isinstance(exc, (OSError, DriverLoadError)) or (isinstance(exc, RuntimeError) and ours):
        return 1
    return None


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser, command = build_parser(argv)
    args = parser.parse_args(argv)
    if command is None:
        parser.error("no command given; choose one of " + ", ".join(c.name for c in COMMANDS))
    from benchctl.loop.stop import StopSignals, exit_status

    try:
        # SIGTERM and SIGHUP unwind every command as Ctrl-C does (devices closed, SLM flat,
        # no partial output); close-loop's run has its own, finer handling inside.
        with StopSignals():
            return int(command.load().run(args) or 0)
    except KeyboardInterrupt as exc:  # Ctrl-C, or a stop signal (benchctl.loop.stop.Stopped)
        signum = getattr(exc, "signum", signal.SIGINT)
        print(f"benchctl: stopped by {signal.Signals(signum).name}; nothing was written", file=sys.stderr)
        return exit_status(signum)
    except Exception as exc:
        status = _exit_status(exc)
        if status is None or args.traceback:
            raise
        print(f"benchctl: error: {_one_line(exc)}", file=sys.stderr)
        return status
