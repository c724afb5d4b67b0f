"""``airloop-bags``: convert data sets to bags, inspect, synthesise and play them.

    airloop-bags convert {nordland,robotcar,tartanair,folder,ros1,multi} ...
    airloop-bags inspect BAG [--json]
    airloop-bags synth ...      (bags_tools.synth.cli, when installed)
    airloop-bags play ...       (bags_tools.play, when installed)

Errors print ONE line ``airloop-bags: error: ...`` on stderr and exit 1
(2 for bad command-line usage, 130 on Ctrl-C); set AIRLOOP_BAGS_DEBUG=1 for
the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

PROG = "airloop-bags"

# Optional subcommands living in other modules: (command, module, attribute).
_OPTIONAL = (("synth", "bags_tools.synth.cli", "add_parser"), ("play", "bags_tools.play", "add_parser"))


def _message(e: BaseException) -> str:
    # KeyError's str() adds quotes; use its argument as the message.
    text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    text = " ".join(str(text).split()) or type(e).__name__
    return text


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line too (subparsers inherit this class)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from bags_tools import converters, inspect

    parser = _Parser(
        prog=PROG, description="Convert data sets to ROS 2 MCAP bags; inspect, synthesise and play them.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    conv = sub.add_parser("convert", help="convert a data set to a ROS 2 MCAP bag")
    conv_sub = conv.add_subparsers(dest="dataset", metavar="DATASET")
    conv_sub.required = True
    converters.add_parsers(conv_sub)
    inspect.add_parser(sub)
    for command, module, attr in _OPTIONAL:
        try:
            mod = importlib.import_module(module)
            register = getattr(mod, attr)
        except ModuleNotFoundError as e:
            if e.name and module.startswith(e.name):
                continue  # not written / not installed: no such subcommand
            _add_broken(sub, command, module, e)
            continue
        except Exception as e:  # noqa: BLE001 - a broken optional module must not break convert/inspect
            _add_broken(sub, command, module, e)
            continue
        register(sub)
    return parser


def _add_broken(sub, name: str, module: str, err: BaseException) -> None:
    """Register the subcommand anyway so that using it reports why it cannot run."""
    p = sub.add_parser(name, help=f"(unavailable: {module} failed to import)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def fail(_a):
        raise RuntimeError(f"{name} is unavailable: importing {module} failed: {_message(err)}")

    p.set_defaults(func=fail)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = os.environ.get("AIRLOOP_BAGS_DEBUG", "") not in ("", "0")
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        from bags_tools.progress import set_quiet

        set_quiet(bool(getattr(args, "quiet", False)))
        args.func(args)
        return 0
    except SystemExit as e:  # argparse usage errors / --help
        return int(e.code) if isinstance(e.code, int) else (0 if e.code is None else 2)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI's contract is one line, no traceback
        if debug:
            raise
        print(f"{PROG}: error: {_message(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
