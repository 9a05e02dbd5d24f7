"""`fasa sweep FILE`: run an experiment file (``experiments/*.toml``), a list of fasa commands as data.

An experiment is what the shell scripts used to be (for each task, ``fasa eval --modes ... --out ...``,
then ``fasa report``), written down instead of programmed, so that a reader sees the whole plan and
``--dry-run`` prints it. The file::

    description = "Below the knee: the static DDIM curve and adaptive modes near it"

    [vars]                              # values a step refers to as {name}; --set NAME=VALUE overrides
    tasks = ["PickCube-v1", "PushCube-v1"]
    workers = 2

    [[step]]
    name = "knee"                       # --only selects steps by name
    command = "eval"                    # any fasa command
    matrix = { task = "{tasks}" }       # one run per value (several keys: every combination)
    args = { task = "{task}", policy = "checkpoints/{task}", episodes = 300, workers = "{workers}",
             modes = ["baseline", "static-4"], out = "results/knee/{task}-ddim-16" }
    when = [{ match = { task = "StackCube-v1" }, args = { episodes = 100 } }]   # per-run overrides
    requires = ["checkpoints/{task}/model.safetensors"]                          # skipped where missing

An argument ``key = value`` becomes ``--key value`` (underscores as dashes; a list gives several
values, ``true``/``false`` a ``--key``/``--no-key`` flag); ``_`` holds positional arguments, where a
``*`` pattern expands to the matching paths (sorted; none: dropped). ``{name}`` in a string is the
variable's value; a string that is exactly ``{name}`` takes its type (a list stays a list). ``python``
runs the step with another interpreter (LeRobot's venv), ``env`` adds environment variables.

Steps run in order, each as its own process; nothing here resumes or skips work: every fasa command
an experiment calls resumes on its own (``fasa eval`` from its episodes.jsonl), so a killed sweep is
started again with the same command.
"""

from __future__ import annotations

import glob
import itertools
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from fasa.errors import UsageError

FILE_KEYS = {"description", "vars", "step"}
STEP_KEYS = {"name", "command", "matrix", "args", "when", "requires", "python", "env"}
WHEN_KEYS = {"match", "args"}
_VARIABLE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


@dataclass(frozen=True)
class Run:
    """One planned command: a step's arguments for one combination of its matrix."""

    step: str
    argv: tuple[str, ...]
    """The fasa command line after ``fasa`` (the command, then its options)."""
    python: str
    env: dict[str, str] = field(default_factory=dict)
    skipped: str | None = None
    """Why the run is left out (a required path is missing), or None."""

    def command_line(self) -> str:
        prefix = " ".join(f"{k}={shlex.quote(v)}" for k, v in self.env.items())
        program = "fasa" if self.python == sys.executable else f"{self.python} -m fasa"
        return " ".join(filter(None, [prefix, program, *(shlex.quote(a) for a in self.argv)]))


def _toml():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise UsageError("fasa sweep reads TOML: use Python 3.11+, or `pip install tomli`") from None
    return tomllib


def load_experiment(path: Path) -> dict:
    """The experiment file, checked for the keys this module knows (a typo is a one-line error)."""
    tomllib = _toml()
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such experiment file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise UsageError(f"{path}: not valid TOML ({error})") from None
    _check_keys(data, FILE_KEYS, f"{path}")
    steps = data.get("step", [])
    if not isinstance(steps, list) or not steps:
        raise UsageError(f"{path}: needs at least one [[step]]")
    for index, step in enumerate(steps):
        where = f"{path}: step {index + 1} ({step.get('name', step.get('command', '?'))})"
        _check_keys(step, STEP_KEYS, where)
        if not isinstance(step.get("command"), str):
            raise UsageError(f"{where}: needs command = a fasa command name")
        for when in step.get("when", []):
            _check_keys(when, WHEN_KEYS, f"{where}: when")
    return data


def _check_keys(table: dict, known: set[str], where: str) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise UsageError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")


def parse_overrides(pairs: tuple[str, ...]) -> dict:
    """``NAME=VALUE`` pairs, each VALUE read as a TOML value (``[1, 2]``, ``3``, ``"x"``) or else as text."""
    tomllib = _toml()

    values = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name:
            raise UsageError(f"--set takes NAME=VALUE, got {pair!r}")
        try:
            values[name] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            values[name] = text
    return values


def substitute(value: Any, variables: dict, where: str) -> Any:
    """``value`` with ``{name}`` replaced by the variables' values (recursively in lists and tables)."""
    if isinstance(value, list):
        return [substitute(v, variables, where) for v in value]
    if isinstance(value, dict):
        return {k: substitute(v, variables, where) for k, v in value.items()}
    if not isinstance(value, str):
        return value

    def lookup(name: str) -> Any:
        if name not in variables:
            raise UsageError(f"{where}: unknown variable {{{name}}} (defined: {', '.join(sorted(variables))})")
        return variables[name]

    whole = _VARIABLE.fullmatch(value)
    if whole:
        return lookup(whole.group(1))
    return _VARIABLE.sub(lambda m: str(lookup(m.group(1))), value)


def to_argv(command: str, args: dict) -> list[str]:
    """A fasa command line from a step's arguments (see the module's docstring). The positional arguments come
    first: after an option that takes several values they would be read as more of its values."""
    argv = [command]
    positional = args.get("_", [])
    for item in positional if isinstance(positional, list) else [positional]:
        item = str(item)
        argv += sorted(glob.glob(item)) if any(c in item for c in "*?[") else [item]
    for key, value in args.items():
        if key == "_":
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif value is False:
            argv.append("--no-" + key.replace("_", "-"))
        elif isinstance(value, list):
            argv += [flag, *(str(v) for v in value)]
        else:
            argv += [flag, str(value)]
    return argv


def plan(experiment: dict, overrides: dict | None = None, only: tuple[str, ...] = ()) -> list[Run]:
    """Every run of the experiment, in order (skipped ones marked), without running anything."""
    variables = {**experiment.get("vars", {}), **(overrides or {})}
    names = [step.get("name", step["command"]) for step in experiment["step"]]
    missing = sorted(set(only) - set(names))
    if missing:
        raise UsageError(f"--only {missing[0]!r}: no step of that name (steps: {', '.join(names)})")
    runs = []
    for name, step in zip(names, experiment["step"], strict=True):
        if only and name not in only:
            continue
        where = f"step {name}"
        matrix = substitute(step.get("matrix", {}), variables, where)
        axes = {key: values if isinstance(values, list) else [values] for key, values in matrix.items()}
        for combination in itertools.product(*axes.values()):
            bound = {**variables, **dict(zip(axes, combination, strict=True))}
            args = dict(substitute(step.get("args", {}), bound, where))
            for when in step.get("when", []):
                if all(bound.get(k) == v for k, v in substitute(when.get("match", {}), bound, where).items()):
                    args |= substitute(when.get("args", {}), bound, where)
            absent = [p for p in substitute(step.get("requires", []), bound, where) if not Path(p).exists()]
            runs.append(
                Run(
                    step=name,
                    argv=tuple(to_argv(step["command"], args)),
                    python=str(substitute(step.get("python", sys.executable), bound, where)),
                    env={k: str(v) for k, v in substitute(step.get("env", {}), bound, where).items()},
                    skipped=f"{absent[0]} is missing" if absent else None,
                )
            )
    return runs


@dataclass(frozen=True)
class SweepArgs:
    """Run an experiment file (experiments/*.toml): its fasa commands in order, each resuming on its own."""

    file: Annotated[Path, tyro.conf.Positional]
    """The experiment file."""
    dry_run: bool = False
    """Print the plan (every command, skipped ones marked) and run nothing."""
    set: tuple[str, ...] = ()
    """Override the file's [vars]: NAME=VALUE, VALUE as TOML (--set 'tasks=["PickCube-v1"]' workers=1)."""
    only: tuple[str, ...] = ()
    """Run only the steps of these names."""
    keep_going: bool = False
    """After a failed command, go on with the next (the sweep still exits 1 at the end)."""


def sweep(args: SweepArgs) -> list[Run]:
    experiment = load_experiment(args.file)
    runs = plan(experiment, parse_overrides(args.set), args.only)
    if experiment.get("description"):
        print(f"# {experiment['description']}")
    if args.dry_run:
        for run in runs:
            print(("# skipped (" + run.skipped + "): " if run.skipped else "") + run.command_line())
        return runs
    failed = []
    for index, run in enumerate(runs, 1):
        if run.skipped:
            print(f"[{index}/{len(runs)}] skipped ({run.skipped}): {run.command_line()}", flush=True)
            continue
        print(f"[{index}/{len(runs)}] {run.command_line()}", flush=True)
        done = subprocess.run([run.python, "-m", "fasa", *run.argv], env=os.environ | run.env)
        if done.returncode:
            failed.append(run)
            print(f"fasa sweep: step {run.step} exited {done.returncode}", file=sys.stderr, flush=True)
            if not args.keep_going:
                raise SystemExit(1)
    if failed:
        raise SystemExit(1)
    return runs
