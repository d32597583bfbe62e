"""The `edge-omen` command: maps flags onto the library and errors onto exit codes.

Each command group is a module here with NAME, AUDIENCE (a key of AUDIENCES), HELP and
add_parser(sub), which calls `sub.add_parser(NAME, description=HELP)`; COMMANDS lists them in the
order `--help` shows them within each audience. Expected errors (EdgeOmenError) become one line on stderr and
their documented exit code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sqlite3
import sys
from types import ModuleType

from .. import __version__
from ..errors import EXIT_INTERNAL, EXIT_IO, EXIT_USAGE, BadInput, DiskError, EdgeOmenError, Unavailable
from . import config as config_cmd
from . import eval as eval_cmd
from . import predict, train
from . import buffer, daemon, demo, jobs, keygen, metrics, model, pack, record, segment, seq, sim, status, step, store
from . import export_cmd, import_cmd, splits_cmd

COMMANDS: tuple[ModuleType, ...] = (demo, daemon, record, keygen, pack, status, model, jobs, buffer, step, seq, store, sim,
                                    segment, metrics, train, predict, eval_cmd, import_cmd, splits_cmd, export_cmd,
                                    config_cmd)

AUDIENCES = (
    ("start", "Start here"),
    ("vehicle", "On the vehicle"),
    ("operator", "Fleet operators"),
    ("engineer", "Engineers (vehicle or bench)"),
    ("researcher", "Researchers"),
)


_SUB_CONFIG, _SUB_SET = "_config_at_", "_set_at_"


class _Parser(argparse.ArgumentParser):
    """Every command also takes --config and --set after its name (`edge-omen record --config F`).

    A subcommand's namespace replaces its parent's values on copy-back, so each level stores them under
    its own name (by depth); main() merges them: the deepest --config wins, --set values add up in order.
    """

    def __init__(self, *args, depth: int = 0, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.depth = depth
        if depth:
            self.add_argument("--config", dest=f"{_SUB_CONFIG}{depth}", metavar="FILE", default=argparse.SUPPRESS,
                              help="TOML configuration (as before the command)")
            self.add_argument("--set", dest=f"{_SUB_SET}{depth}", action="append", default=argparse.SUPPRESS,
                              metavar="SECTION.KEY=VALUE", help="override one configuration value (repeatable)")

    def add_subparsers(self, **kwargs):  # type: ignore[no-untyped-def]
        return super().add_subparsers(**kwargs, parser_class=functools.partial(_Parser, depth=self.depth + 1))

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        sys.stderr.write(f"edge-omen: usage error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    lines = []
    for key, title in AUDIENCES:
        mods = [m for m in COMMANDS if m.AUDIENCE == key]
        if mods:
            lines.append(f"{title}:")
            lines.extend(f"  {m.NAME:<12} {m.HELP}" for m in mods)
            lines.append("")
    lines.append("Exit codes are listed in the README; `edge-omen COMMAND --help` for a command's flags.")
    parser = _Parser(
        prog="edge-omen",
        description="On-vehicle class-incremental motion forecasting (OMEN).",
        epilog="\n".join(lines),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"edge-omen {__version__}")
    parser.add_argument("--config", metavar="FILE", help="TOML configuration (default: $EDGE_OMEN_CONFIG)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one configuration value (repeatable)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", help="one of the commands below")
    for m in COMMANDS:
        m.add_parser(sub)
    return parser


LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s %(message)s"  # messages are "event=... key=value ..."


def _by_depth(args: argparse.Namespace, prefix: str) -> list:  # type: ignore[type-arg]
    return [v for _, v in sorted((int(k[len(prefix):]), v) for k, v in vars(args).items() if k.startswith(prefix))]


def _merge_global_options(args: argparse.Namespace) -> None:
    for values in _by_depth(args, _SUB_SET):
        args.overrides = args.overrides + values
    configs = _by_depth(args, _SUB_CONFIG)
    if configs:
        args.config = configs[-1]


def _setup_logging(args: argparse.Namespace) -> None:
    """Log to stderr (journald on the vehicle) at the configured level; a bad config is the command's to report."""
    level = "info"
    try:
        from ..config import load_config

        level = load_config(args.config, overrides=args.overrides).log.level
    except EdgeOmenError:
        pass
    logging.basicConfig(level=level.upper(), format=LOG_FORMAT, stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _merge_global_options(args)
    try:
        _setup_logging(args)
        return int(args.func(args) or 0)
    except EdgeOmenError as e:
        sys.stderr.write(f"edge-omen: error: {e}\n")
        return e.exit_code
    except sqlite3.DatabaseError as e:  # the catalog found damaged or busy after it opened
        err = _catalog_error(e)
        if err is None:
            raise
        sys.stderr.write(f"edge-omen: error: {err}\n")
        return err.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("edge-omen: interrupted\n")
        return 130
    except BrokenPipeError:
        return 0
    except OSError as e:  # a fault of the machine that no check named first: one line all the same
        where = f" ({e.filename})" if e.filename else ""
        hint = "; check its owner and mode" if isinstance(e, PermissionError) else ""
        sys.stderr.write(f"edge-omen: error: {e.strerror or e}{where}{hint}\n")
        return EXIT_IO
    except Exception as e:
        if (torch := sys.modules.get("torch")) is not None and isinstance(e, torch.OutOfMemoryError):
            from ..train.device_memory import out_of_memory

            err = out_of_memory(e)
            sys.stderr.write(f"edge-omen: error: {err}\n")
            return err.exit_code
        import traceback

        traceback.print_exc()
        sys.stderr.write("edge-omen: internal error: this is a bug, please report it with the traceback above\n")
        return EXIT_INTERNAL


def _catalog_error(e: sqlite3.DatabaseError) -> EdgeOmenError | None:
    from ..store.catalog import RECOVER_HINT, access_error, is_damage

    if (denied := access_error(e, None)) is not None:
        return denied
    if is_damage(e):
        return BadInput(f"the store catalog is damaged: {e}", RECOVER_HINT)
    name = getattr(e, "sqlite_errorname", "")
    if name in ("SQLITE_BUSY", "SQLITE_LOCKED"):
        return Unavailable(f"the store catalog stayed locked for 30 s: {e}",
                           "another edge-omen process holds it (`edge-omen status`); try again")
    if name == "SQLITE_FULL":
        return DiskError(f"disk full while writing the store catalog: {e}", "free space on the store's disk")
    if name.startswith("SQLITE_IOERR"):
        return DiskError(f"I/O error on the store catalog: {e}", "check the store's disk (dmesg, `edge-omen store verify`)")
    return None


def entry() -> None:
    raise SystemExit(main())
