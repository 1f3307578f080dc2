"""Typed command lines for the config dataclasses (tyro): ``--help`` lists every setting, an error is one line.

``python recipes/flowdagger_metaworld.py --help`` lists each field of
:class:`~fdtorchrl.experiment.ExperimentConfig` with its type, default and
docstring; ``--algorithm NAME`` selects which algorithm's config dataclass
types the ``--algo.*`` settings (``--algorithm dsrl --help`` lists DSRL's).
Values are spelled ``--episodes 20``, ``--progress false``, ``--takeover_steps None``,
``--random_takeover 20 120`` (or ``20,120``), ``--logger ""``; a free dict takes
``--algo.inverter_kwargs.tol 1e-5`` (or ``--algo.inverter_kwargs tol 1e-5 num_iters 3``).
Only the algorithm settings given on the command line go into ``ExperimentConfig.algo``.

:func:`apply_overrides` raises :class:`CLIError` (a ``ValueError``); :func:`from_cli`, for a
program's ``main``, turns it (and any ``ValueError`` / ``TypeError`` a config raises on its
values) into one ``error: ...`` line on stderr and exit code 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import re
import sys
import typing
from collections.abc import Iterator, Sequence
from typing import Annotated, Any, Literal, TypeVar

import tyro
from tyro.constructors import ConstructorRegistry, PrimitiveConstructorSpec, PrimitiveTypeInfo

from fdtorchrl.registry import load_plugins

T = TypeVar("T")

_TRUE, _FALSE = ("true", "yes", "1"), ("false", "no", "0")


class CLIError(ValueError):
    """A command line that does not parse, or a value a config refuses: one line of text."""


# --- value spellings ------------------------------------------------------------------
def literal(text: str) -> Any:
    """``text`` as the int, float, bool, ``None``, list of numbers (``[0.1,0,0,0]``, JSON) or string it
    spells (a free dict's values, e.g. ``--operator_model bias [0.1,0,0,0]``).

    Examples:
        >>> literal("3"), literal("1e-5"), literal("none"), literal("[0.1, 0, -2]"), literal("fp")
        (3, 1e-05, None, [0.1, 0, -2], 'fp')
    """
    if text.startswith("[") and text.endswith("]"):
        try:
            value = json.loads(text)  # data, never code
        except ValueError:
            value = None
        if isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return value
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def _bool(args: list[str]) -> bool:
    text = args[0].lower()
    if text not in _TRUE + _FALSE:
        raise ValueError(f"expected true or false, got {args[0]!r}")
    return text in _TRUE


def _none(args: list[str]) -> None:
    if args[0].lower() != "none":
        raise ValueError(f"expected None, got {args[0]!r}")


def _registry() -> ConstructorRegistry:
    """tyro's rules, plus the spellings this project's command lines always took."""
    registry = ConstructorRegistry()

    @registry.primitive_rule
    def number_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type not in (int, float):
            return None

        def parse(args: list[str], cast: type = info.type) -> int | float:
            try:
                return cast(args[0])
            except ValueError:
                raise ValueError(f"expected {cast.__name__}, got {args[0]!r}") from None

        return PrimitiveConstructorSpec(
            nargs=1,
            metavar=info.type.__name__.upper(),
            instance_from_str=parse,
            is_instance=lambda x, t=info.type: isinstance(x, t) or (t is float and isinstance(x, int)),
            str_from_instance=lambda x: [str(x)],
        )

    @registry.primitive_rule
    def bool_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type is not bool:
            return None
        return PrimitiveConstructorSpec(
            nargs=1,
            metavar="{true,false}",
            instance_from_str=_bool,
            is_instance=lambda x: isinstance(x, bool),
            str_from_instance=lambda x: [str(x).lower()],
        )

    @registry.primitive_rule
    def none_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type is not type(None):
            return None
        return PrimitiveConstructorSpec(
            nargs=1,
            metavar="{None}",
            instance_from_str=_none,
            is_instance=lambda x: x is None,
            str_from_instance=lambda x: ["None"],
        )

    @registry.primitive_rule
    def any_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        if info.type is not Any:
            return None
        return PrimitiveConstructorSpec(
            nargs=1,
            metavar="VALUE",
            instance_from_str=lambda args: literal(args[0]),
            is_instance=lambda x: True,
            str_from_instance=lambda x: [str(x)],
        )

    @registry.primitive_rule
    def comma_tuple_rule(info: PrimitiveTypeInfo) -> PrimitiveConstructorSpec | None:
        types = typing.get_args(info.type)
        if info.type_origin is not tuple or len(types) < 2 or not set(types) <= {int, float, str}:
            return None

        def parse(args: list[str]) -> tuple:
            parts = args[0].split(",") if len(args) == 1 else args
            if len(parts) != len(types):
                raise ValueError(f"expected {len(types)} values, got {' '.join(args)!r}")
            try:
                return tuple(t(p) for t, p in zip(types, parts))
            except ValueError:
                raise ValueError(f"expected {' '.join(t.__name__ for t in types)}, got {' '.join(args)!r}") from None

        return PrimitiveConstructorSpec(
            nargs=(1, len(types)),
            metavar=" ".join(t.__name__.upper() for t in types),
            instance_from_str=parse,
            is_instance=lambda x: isinstance(x, tuple) and len(x) == len(types),
            str_from_instance=lambda x: [str(v) for v in x],
        )

    return registry


# --- parsing ---------------------------------------------------------------------------
_BOX = re.compile(r"[\u2500-\u257f]")  # box-drawing characters
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def one_line(report: str) -> str:
    """tyro's boxed error report as one line: its message (and the options it suggests), without help text."""
    lines = [_BOX.sub("", _ANSI.sub("", line)).strip() for line in report.splitlines()]
    lines = [line for line in lines if line]
    title, message, suggested, suggesting = "", [], [], False
    for line in lines:
        if line.startswith(("Argument helptext:", "For full helptext", "usage:")):
            break
        if line.startswith("Perhaps you meant"):
            suggesting = True
        elif suggesting:
            if line.startswith("--"):
                suggested.append(line.split()[0])
        elif not title and not message and len(lines) > 1 and re.fullmatch(r"[A-Z][\w ]*", line):
            title = line  # the box's title, e.g. "Value error": the message says more
        else:
            message.append(line)
    text = " ".join(" ".join(message).split()).split(" Got errors:")[0]  # a union's per-type reasons
    if suggested:
        text += f" (did you mean {', '.join(suggested[:4])}?)"
    return text or title or "invalid command line"


def parse(target: Any, argv: Sequence[str], *, default: Any = None, prog: str | None = None, description: str | None = None) -> Any:
    """``tyro.cli(target, args=argv)`` with this project's spellings; a parse error raises :class:`CLIError`.

    ``--help`` prints the help and raises ``SystemExit(0)`` as usual.

    Args:
        target: a dataclass type, or a union of them as subcommands.
        argv: the command line, without the program name.

    Keyword Args:
        default: an instance of ``target`` whose values are the defaults.
        prog: program name shown in the help.
        description: help text shown above the settings (default: the dataclass' docstring).
    """
    kwargs: dict[str, Any] = dict(args=list(argv), prog=prog, description=description, use_underscores=True, config=(tyro.conf.FlagConversionOff,), registry=_registry())
    if default is not None:
        kwargs["default"] = default
    report = io.StringIO()
    try:
        with contextlib.redirect_stderr(report):
            out = tyro.cli(target, **kwargs)
    except SystemExit as exit_:
        if exit_.code in (0, None):
            raise
        raise CLIError(one_line(_unwrapped_report(target, kwargs))) from None
    sys.stderr.write(report.getvalue())  # warnings, if any
    return out


def _unwrapped_report(target: Any, kwargs: dict[str, Any]) -> str:
    """tyro's error report for the same call, rendered without line wrapping (a long value stays whole)."""
    report, columns = io.StringIO(), os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100000"
    try:
        with contextlib.redirect_stderr(report), contextlib.suppress(SystemExit):
            tyro.cli(target, **kwargs)
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return report.getvalue()


def with_types(cls: type, drop: Sequence[str] = (), **types: Any) -> type:
    """A copy of the dataclass ``cls`` (same fields, defaults and docstring) with some fields' types replaced, and the fields ``drop`` left out."""
    hints = typing.get_type_hints(cls, include_extras=True)
    spec = []
    for f in (f for f in dataclasses.fields(cls) if f.name not in drop):
        default: dict[str, Any] = {"default": f.default} if f.default is not dataclasses.MISSING else {"default_factory": f.default_factory}
        spec.append((f.name, types.get(f.name, hints[f.name]), dataclasses.field(**default)))
    copy = dataclasses.make_dataclass(cls.__name__, spec)
    copy.__doc__ = cls.__doc__  # tyro reads each field's help from the "Attributes:" section
    return copy


def _path(token: str) -> list[str]:
    """``--a.b-c.d=1`` -> ``["a", "b_c", "d"]``; ``[]`` for a token that is no option."""
    if not token.startswith("--"):
        return []
    return [part.replace("-", "_") for part in token[2:].split("=", 1)[0].split(".")]


def _flag_name(token: str, prefix: str) -> str | None:
    """The field name ``--<prefix>name[.key][=value]`` sets, ``None`` for other tokens."""
    head = [p for p in prefix.split(".") if p]
    path = _path(token)
    return path[len(head)] if len(path) > len(head) and path[: len(head)] == head else None


def pop_dict_items(argv: Sequence[str], prefix: str, names: Sequence[str]) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """Take ``--<prefix>NAME.KEY VALUE`` (or ``=VALUE``) out of ``argv`` for each dict field NAME.

    Returns the rest of ``argv`` and ``{NAME: {KEY: literal(VALUE)}}``.
    """
    depth = len([p for p in prefix.split(".") if p])
    rest, items, tokens = [], {}, list(argv)
    while tokens:
        token = tokens.pop(0)
        name, path = _flag_name(token, prefix), _path(token)
        if name not in names or len(path) != depth + 2:
            rest.append(token)
            continue
        if "=" in token:
            value = token.split("=", 1)[1]
        elif tokens and not tokens[0].startswith("--"):
            value = tokens.pop(0)
        else:
            raise CLIError(f"{token} expects a value")
        items.setdefault(name, {})[path[-1]] = literal(value)
    return rest, items


def pop_plugins(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """``(rest, modules)``: ``argv`` without its ``--plugin MODULE`` (or ``--plugin=MODULE``) options, and
    those modules, in order. They are imported before the other flags are read, so the names they
    register are choices of the flags (:func:`fdtorchrl.registry.load_plugins`)."""
    rest, modules, tokens = [], [], iter(argv)
    for token in tokens:
        if token == "--plugin":
            value = next(tokens, None)
            if value is None or value.startswith("--"):
                raise CLIError("--plugin expects a module path, e.g. --plugin my_package.plugin")
            modules.append(value)
        elif token.startswith("--plugin="):
            modules.append(token.split("=", 1)[1])
        else:
            rest.append(token)
    return rest, modules


def given_settings(settings: Any, argv: Sequence[str], prefix: str, items: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The fields of the parsed dataclass ``settings`` that ``argv`` set as ``--<prefix>name``.

    ``items`` (from :func:`pop_dict_items`) are merged into their dict fields.
    """
    names = {f.name for f in dataclasses.fields(settings)}
    given = {n for n in (_flag_name(t, prefix) for t in argv) if n in names} | set(items or {})
    out = {n: getattr(settings, n) for n in sorted(given)}
    for name, entries in (items or {}).items():
        out[name] = {**out[name], **entries}
    return out


def _dict_fields(cls: type) -> list[str]:
    return [n for n, t in typing.get_type_hints(cls).items() if typing.get_origin(t) is dict]


def cut_list(names: list[str]) -> str:
    return ", ".join(f"algo.{n}" for n in names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def _algorithm(argv: Sequence[str], default: str) -> str:
    from fdtorchrl.algorithms import ALGORITHMS

    name = default
    for i, token in enumerate(argv):
        if token == "--algorithm" and i + 1 < len(argv):
            name = argv[i + 1]
        elif token.startswith("--algorithm="):
            name = token.split("=", 1)[1]
    if name not in ALGORITHMS:
        raise CLIError(f"--algorithm: {ALGORITHMS.unknown(name)}")
    return name


def _refuse_others_settings(argv: Sequence[str], name: str) -> None:
    """Raise :class:`CLIError` for an ``--algo.NAME`` that is no setting of algorithm ``name`` but one of others'."""
    from fdtorchrl.algorithms import owners_of, settings_of

    own = settings_of(name)
    for field in filter(None, (_flag_name(t, "algo.") for t in argv)):
        owners = owners_of(field)
        if owners and field not in own:
            raise CLIError(f"--algo.{field} is a setting of {', '.join(owners)}, not of {name}: pick --algorithm {owners[0]}, or see --algorithm {name} --help for {name}'s settings")


def _apply_experiment(config: Any, argv: Sequence[str], prog: str | None, description: str | None) -> Any:
    from fdtorchrl.algorithms import ALGORITHMS

    name = _algorithm(argv, config.algorithm)
    _refuse_others_settings(argv, name)
    from fdtorchrl.experiment import BUDGET

    argv = [f"--{t.split('.', 1)[1]}" if _flag_name(t, "algo.") in BUDGET else t for t in argv]  # --algo.batch_size is --batch_size
    for name_ in BUDGET:
        if sum(_flag_name(t, "") == name_ for t in argv) > 1:
            raise CLIError(f"--{name_} is given twice (as --{name_} or --algo.{name_}): give it once")
    algo_cls = with_types(ALGORITHMS[name].config_cls, drop=BUDGET)  # --help: the algorithm's own settings; the budget is the experiment's
    help_ = f"the {name!r} algorithm's settings ({algo_cls.__name__}; --algorithm NAME --help lists another's); only those given are stored"
    schema = with_types(type(config), algorithm=Literal[tuple(sorted(ALGORITHMS))], algo=Annotated[algo_cls, tyro.conf.arg(help=help_)])
    preset = dict(config.algo)
    if preset and name != config.algorithm:  # never dropped, never carried to another algorithm unasked
        raise CLIError(
            f"the defaults set {config.algorithm}'s settings {cut_list(sorted(preset))}, which --algorithm {name} would drop: "
            f"start from defaults without them (the budget, --updates_per_episode and --batch_size, is kept across algorithms)"
        )
    rest, items = pop_dict_items(argv, "algo.", _dict_fields(algo_cls))
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    default = schema(**{**values, "algorithm": name, "algo": algo_cls(**preset)})
    parsed = parse(schema, rest, default=default, prog=prog, description=description)
    algo = {**preset, **given_settings(parsed.algo, rest, "algo.", items)}
    follows = "task" not in given_settings(parsed.base, rest, "base.")  # base.task follows task, unless given (ExperimentConfig checks it)
    base = {**dataclasses.asdict(parsed.base), "task": parsed.task} if follows else parsed.base
    result = dataclasses.replace(config, **{**{k: getattr(parsed, k) for k in values}, "algo": algo, "base": base})
    result.algo_config()  # every algorithm setting range-checked here, the CLI's copy of its dataclass checks none
    return result


def apply_overrides(config: T, argv: Sequence[str], *, prog: str | None = None, description: str | None = None) -> T:
    """``config`` (a dataclass instance) with the command line ``argv`` applied.

    An :class:`~fdtorchrl.experiment.ExperimentConfig` gets its ``--algo.*`` settings typed by
    the algorithm ``--algorithm`` (or ``config.algorithm``) names, and only those given are
    added to ``config.algo``.

    Args:
        config: the defaults, e.g. ``ExperimentConfig()`` or ``lift_config()``.
        argv: the command line, without the program name.

    Keyword Args:
        prog: program name shown in the help.
        description: help text shown above the settings.

    Raises:
        CLIError: ``argv`` does not parse, or a config refused a value (the message is one line).

    Examples:
        >>> from fdtorchrl.experiment import ExperimentConfig
        >>> cfg = apply_overrides(ExperimentConfig(), ["--episodes", "20", "--algo.lr", "3e-4"])
        >>> cfg.episodes, cfg.algo
        (20, {'lr': 0.0003})
    """
    from fdtorchrl.experiment import ExperimentConfig

    with _config_errors():
        argv, modules = pop_plugins(argv)
        try:
            load_plugins(modules)
        except ImportError as err:
            raise CLIError(str(err)) from err
        if modules and "plugins" in {f.name for f in dataclasses.fields(config)}:
            config = dataclasses.replace(config, plugins=tuple(dict.fromkeys([*config.plugins, *modules])))
        if isinstance(config, ExperimentConfig):
            return _apply_experiment(config, argv, prog, description)
        return parse(type(config), argv, default=config, prog=prog, description=description)


@contextlib.contextmanager
def _config_errors() -> Iterator[None]:
    try:
        yield
    except CLIError:
        raise
    except (ValueError, TypeError) as err:  # a config's __post_init__ refusing a value
        raise CLIError(" ".join(str(err).split())) from err


@contextlib.contextmanager
def exit_on_error(*also: type[Exception]) -> Iterator[None]:
    """Turn a :class:`CLIError`, ``ValueError``, ``TypeError`` (or one of ``also``) inside into
    ``error: ...`` on stderr and exit code 2.

    Wrap what reads the command line, not the run it starts: a bug deeper down keeps its traceback.
    """
    with exit_on(ValueError, TypeError, *also):
        yield


@contextlib.contextmanager
def exit_on(*errors: type[BaseException]) -> Iterator[None]:
    """Turn one of ``errors`` raised inside into ``error: ...`` on stderr and exit code 2 (and nothing else).

    Wrap a run with ``exit_on(WorkerDied)``: a dead worker is one line, a bug keeps its traceback.
    """
    try:
        yield
    except errors as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        raise SystemExit(2) from None


@contextlib.contextmanager
def exit_on_stop() -> Iterator[None]:
    """Wrap a session's run: what stops it on purpose, having checkpointed everything it kept, is one
    ``error: ...`` line and exit code 2: a dead evaluation worker (:class:`~fdtorchrl.workers.WorkerDied`),
    a buffer of corrections at its ``max_capacity`` (:class:`~fdtorchrl.data.storage.BufferFull`).
    Any other error keeps its traceback."""
    from fdtorchrl.data.storage import BufferFull
    from fdtorchrl.workers import WorkerDied

    with exit_on(WorkerDied, BufferFull):
        yield


def from_cli(config: T, argv: Sequence[str] | None = None, *, prog: str | None = None, description: str | None = None) -> T:
    """:func:`apply_overrides` for a program's ``main``: an error is one line on stderr and exit code 2.

    Args:
        config: the defaults.
        argv: the command line (default ``sys.argv[1:]``).

    Keyword Args:
        prog: program name shown in the help.
        description: help text shown above the settings.
    """
    with exit_on_error():
        return apply_overrides(config, sys.argv[1:] if argv is None else argv, prog=prog, description=description)


# --- resuming a session ------------------------------------------------------------------
RunDir = Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR", help="the session's run directory")]


@dataclasses.dataclass
class Resume:
    """Continue a killed session from its last checkpoint (at most the episode in progress is lost)."""

    run_dir: RunDir
    restart: bool = False
    """start over from episode 0, deleting the episodes and buffers of a session that has no checkpoint"""
    device: str | None = None
    """move the networks to this device ("cpu", "cuda", ...; default: the one the session ran on)"""
    progress: bool | None = None
    """show progress bars (default: as the session was started)"""
    logger: str | None = None
    """the metrics' TorchRL logger from here on: "csv", "tensorboard", "wandb" or "" for none (default: as the session was started)"""

    def options(self) -> dict[str, Any]:
        """The keyword arguments of :meth:`~fdtorchrl.session.Session.open` these settings give."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "run_dir"}


def finished_note(session: Any) -> str | None:
    """The line a resume command prints before the summary of a session that has nothing left to run (else ``None``)."""
    if not session.finished:
        return None
    return f"{session.run_dir}: the session finished all {session.cfg.episodes} episodes; nothing to resume (its summary follows)"
