"""``jaxcutin`` command line: ``sweep``, ``one-case``, ``reproduce``, ``tune``, ``boundary``,
``montecarlo``, ``robustness``, ``rare``, ``falsify`` (and ``export``).

One module a command (its ``add_parser(sub, common)`` and ``run(args) -> int``); what they
share (the common flags, the error line, the checks of ``--params`` and the perception
flags) is in :mod:`jaxcutin.cli.common`. Arguments are checked (names, ranges, a writable
``--out``) before anything is compiled; errors print one line naming the parameter and
exit with status 2.
"""

from __future__ import annotations

import argparse
import sys

from . import boundary, falsify, montecarlo, one_case, rare, reproduce, robustness, sweep, tune
from .common import (  # noqa: F401 (the names this module had before it was a package)
    FLAGS,
    INTEGERS,
    PERCEPTION_FLAGS,
    UsageError,
    _devices,
    _err,
    _flagged,
    _integer,
    _model_params,
    _number,
    _params_flags,
    _perception,
    _perception_flags,
    _read_cases,
    common_parser,
)
from .sweep import _print_table  # noqa: F401

# the commands in the order `jaxcutin --help` lists them ("export": jaxcutin.export's own)
COMMANDS = {"sweep": sweep, "export": None, "reproduce": reproduce, "tune": tune,
            "boundary": boundary, "montecarlo": montecarlo, "rare": rare, "falsify": falsify,
            "robustness": robustness, "one-case": one_case}

# each command's run, by the name it had in the one-module command line
cmd_sweep, cmd_reproduce, cmd_tune = sweep.run, reproduce.run, tune.run
cmd_boundary, cmd_montecarlo, cmd_rare = boundary.run, montecarlo.run, rare.run
cmd_falsify, cmd_robustness, cmd_one_case = falsify.run, robustness.run, one_case.run


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxcutin",
        description="JRC-FSM cut-in scenarios and safety models as one batched JAX scan.",
    )
    p.add_argument("--version", action=_Version, nargs=0,
                   help="print the version and the compilation cache's folder, and exit")
    common = common_parser()
    sub = p.add_subparsers(dest="command", required=True)
    for module in COMMANDS.values():
        if module is None:
            from .. import export  # jaxcutin export: concrete OpenSCENARIO files

            module = export
        module.add_parser(sub, common)
    return p


class _Version(argparse.Action):
    """``--version``, printed as it is (argparse's own action wraps long paths)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version_text())
        parser.exit()


def _version_text() -> str:
    from .. import __version__, _config

    folder = _config.cache_dir()
    where = f"compilation cache: {folder}" if folder else "compilation cache: off"
    return f"jaxcutin {__version__}; {where}"


def _check_kernel() -> None:
    """``JAXCUTIN_KERNEL=1`` without numba: a usage error before anything compiles."""
    from ..lateral_evidence import kernel

    try:
        kernel.check()
    except RuntimeError as e:
        raise UsageError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.no_cache:
        from .. import _config

        _config.configure_cache(enabled=False)
    try:
        _check_kernel()
        if args.command == "export":
            from .. import export

            return export.cmd(args, UsageError)
        return COMMANDS[args.command].run(args)
    except UsageError as e:
        _err(f"jaxcutin {args.command}: error: {e}")
        return 2
    except KeyboardInterrupt:
        _err("interrupted; no partial file was left behind")
        return 130
    except BrokenPipeError:  # e.g. piped into `head`: stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
