"""Small helpers shared by the experiment scripts (cleanrl style: one file per experiment).

* :func:`parse_args`: a tiny argparse built from a ``@dataclass`` of options. Each field becomes
  ``--field-name`` (``--field_name`` works too) typed from its annotation; the help text is the
  string literal written right below the field (an attribute docstring)::

      @dataclass
      class Args:
          samples: int = 300
          \"\"\"proposals per MPC step\"\"\"
          quick: bool = False
          \"\"\"tiny budget (smoke test)\"\"\"

      args = parse_args(Args)          # Args instance

  A ``bool`` field defaulting to False is a flag (``--quick``); one defaulting to True gets
  ``--no-name``. Supported types: bool, int, float, str. A ``%`` in a docstring is shown as
  written (escaped for argparse's %-formatting of help strings).
* :func:`default_out`: where a script writes without ``--out``. Its ``out`` default (the committed
  results) for a full run; ``runs/<script>/`` for a ``--quick`` one (:func:`parse_args` applies it),
  so a smoke run never overwrites committed results.
* :func:`markdown_table` and :func:`fmt`: formatting for result tables (those of :mod:`nftorch.tables`,
  re-exported here for the scripts).
* :func:`run_jobs`: a list of jobs on spawned worker processes (one torch thread each), with a bar.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import subprocess
import sys
import textwrap
import typing
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Sequence

from nftorch.tables import fmt, markdown_table  # noqa: F401 - re-exported for the scripts

RUNS = "runs"  #: gitignored folder of the quick (smoke) runs' outputs, :func:`default_out`


def percent_cell(fraction: float) -> str:
    """A fraction as a percentage table cell (``0.0123`` -> ``1.23%``); n/a where nothing was measured."""
    import math

    return "n/a" if not math.isfinite(fraction) else f"{100 * fraction:.2f}%"


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` from the string literals written right below the fields of ``cls``."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in the help, except for on/off flags, whose help already says which way they go."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            return action.help or ""
        return super()._get_help_string(action)


def build_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    """An ``argparse.ArgumentParser`` with one option per field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    parser = argparse.ArgumentParser(description=description or (inspect.getdoc(cls) or "").split("\n")[0],
                                     formatter_class=_HelpFormatter)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        dashed, under = "--" + f.name.replace("_", "-"), "--" + f.name
        names = [dashed] + ([under] if under != dashed else [])
        help_text = docs.get(f.name, "").replace("%", "%%")  # argparse %-formats help strings
        if f.name == "out" and _writes_quick_runs(cls):
            help_text += f"; with --quick: {default_out(_script_of(cls), default, quick=True)}"
        if kind is bool:
            if default:
                parser.add_argument(*[n.replace("--", "--no-", 1) for n in names], dest=f.name,
                                    action="store_false", help=f"turn off (on by default): {help_text}")
            else:
                parser.add_argument(*names, dest=f.name, action="store_true", help=f"{help_text} (off by default)")
        elif kind in (int, float, str):
            parser.add_argument(*names, dest=f.name, type=kind, default=default, metavar=kind.__name__.upper(),
                                help=help_text)
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported option type {kind!r}")
    return parser


def default_out(script: str, committed: str, quick: bool) -> str:
    """Where ``experiments/<script>.py`` writes when not given ``--out``: its committed results folder
    ``committed`` for a full run, ``runs/<script>`` (gitignored) for a ``--quick`` one, so that a smoke
    run never overwrites committed results. Relative to the working directory (the repository root)."""
    return f"{RUNS}/{script}" if quick else committed


def parse_args(cls: type, argv: Sequence[str] | None = None, description: str | None = None):
    """Parse ``argv`` (default ``sys.argv[1:]``) into an instance of the dataclass ``cls``.

    A script with ``quick`` and ``out`` options run with ``--quick`` and no ``--out`` gets
    :func:`default_out`'s folder, not the ``out`` default (its committed results)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = cls(**vars(build_parser(cls, description).parse_args(argv)))
    if _writes_quick_runs(cls) and "out" not in explicit_options(cls, argv):
        args = dataclasses.replace(args, out=default_out(_script_of(cls), args.out, args.quick))
    return args


def _writes_quick_runs(cls: type) -> bool:
    """Whether the options ``cls`` have ``quick`` and ``out`` (the scripts :func:`default_out` is for)."""
    return {"quick", "out"} <= {f.name for f in dataclasses.fields(cls)}


def _script_of(cls: type) -> str:
    """``NAME`` of the ``experiments/NAME.py`` that defines ``cls``."""
    return Path(inspect.getfile(cls)).stem


def explicit_options(cls: type, argv: Sequence[str]) -> set[str]:
    """Names of the fields of ``cls`` given explicitly on the command line ``argv``."""
    given = {a.split("=", 1)[0] for a in argv if a.startswith("--")}
    return {f.name for f in dataclasses.fields(cls)
            if given & {"--" + f.name, "--" + f.name.replace("_", "-"), "--no-" + f.name.replace("_", "-"),
                        "--no-" + f.name}}


def is_scenario_file(path) -> bool:
    """False for the files an ADS-B import writes beside its scenarios (``NAME.adsb.json`` metadata,
    ``manifest.json``), True for any other path."""
    name = str(path).replace("\\", "/").rsplit("/", 1)[-1]
    return not (name.endswith(".adsb.json") or name == "manifest.json")


def level_name(level: int, name: str) -> str:
    """The traffic benchmark's name for recorded snapshot ``name`` imported at flight level ``level`` alone."""
    return f"fl{level}/{name}"


def level_of(name: str) -> int | None:
    """The flight level of a benchmark encounter imported one level at a time (:func:`level_name`), else None."""
    match = re.match(r"fl(\d+)/", name)
    return int(match.group(1)) if match else None


def init_worker() -> None:
    """One torch thread per process (two on 2 shared cores were 40-250x slower, docs/performance.md)."""
    import torch

    torch.set_num_threads(1)


def run_jobs(fn, jobs: list[tuple], workers: int, desc: str, unit: str) -> list:
    """``[fn(*job) for job in jobs]``, on ``workers`` processes (spawned: no state shared with this one)."""
    from tqdm.auto import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit=unit)
    if workers <= 1:
        out = []
        for job in jobs:
            out.append(fn(*job))
            bar.update(1)
        bar.close()
        return out
    out = [None] * len(jobs)
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=init_worker) as pool:
        futures = {pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            out[futures[fut]] = fut.result()
            bar.update(1)
    bar.close()
    return out


def git_commit() -> str | None:
    """The checkout's commit (with ``+dirty`` for uncommitted changes to nftorch/ or experiments/), or None
    outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "nftorch",
                                "experiments"], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")
