"""Node commands generated from the node's pydantic settings: one source of truth for every option.

Each settings field becomes a flag ``--field-name`` (plus any alias its ``json_schema_extra``
names, see :func:`common.cli.meta.cli`), typed from the field (``--x/--no-x`` for a bool, the
choices of a ``Literal``, a path, an optional number), with the field's description as its help,
the field's default shown, and the help naming the environment variable pydantic really reads:
the settings' ``env_prefix`` + the field name, in capitals.

A flag left out passes nothing, so pydantic takes the variable or the default; a flag given wins.
Before the settings are built, any ``<env_prefix>*`` variable that names no field is refused (a
typo silently ignored is how a container runs with the wrong configuration), and a validation
error becomes one line naming the flag or the variable the bad value came from.
"""

from __future__ import annotations

import difflib
import inspect
import os
import reprlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from types import NoneType, UnionType
from typing import Any, TypeVar, Union, get_args, get_origin

import typer
from pydantic import ValidationError
from pydantic_settings import BaseSettings
from rich.markup import escape

from common.cli.errors import fail
from common.cli.meta import ALIASES_KEY, FLAG_KEY, HIDDEN_KEY, PANEL_KEY

S = TypeVar("S", bound=BaseSettings)

_short = reprlib.Repr()
_short.maxstring = 40
_short.maxother = 40


@dataclass(frozen=True)
class NodeOption:
    """One settings field as the command line and the environment see it."""

    field: str
    flags: tuple[str, ...]  # "--field-name" first, then the aliases
    env: str  # the variable pydantic reads, e.g. BEVSPLIT_VEHICLE_PERIOD_MS
    type: Any  # the field's type without ``None``
    default: Any  # the settings' default (None: none, or required)
    description: str
    panel: str | None
    hidden: bool = False

    @property
    def flag(self) -> str:
        return self.flags[0]

    @property
    def is_bool(self) -> bool:
        return self.type is bool

    def help(self) -> str:
        return f"{self.description} {escape(f'[env: {self.env}]')}"

    def parameter(self) -> inspect.Parameter:
        """The typer parameter, with the settings' default (shown in the help); whether a value
        came from the command line is told by its parameter source, not by its value."""
        decls = [f"{f}/--no-{f[2:]}" for f in self.flags] if self.is_bool else list(self.flags)
        info = typer.Option(
            self.default,
            *decls,
            help=self.help(),
            show_default=self.default is not None,
            rich_help_panel=self.panel,
            hidden=self.hidden,
        )
        return inspect.Parameter(
            self.field, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=self.type | None
        )


def env_prefix(settings_cls: type[BaseSettings]) -> str:
    return str(settings_cls.model_config.get("env_prefix", "")).upper()


def _without_none(annotation: Any) -> Any:
    if get_origin(annotation) in (Union, UnionType):
        args = [a for a in get_args(annotation) if a is not NoneType]
        if len(args) == 1:
            return args[0]
    return annotation


def node_options(settings_cls: type[BaseSettings]) -> tuple[NodeOption, ...]:
    """Every field of ``settings_cls`` as a :class:`NodeOption`, in declaration order."""
    prefix = env_prefix(settings_cls)
    out = []
    for name, info in settings_cls.model_fields.items():
        extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
        aliases = tuple(str(a) for a in extra.get(ALIASES_KEY, ()))  # type: ignore[union-attr]
        panel = extra.get(PANEL_KEY)
        default = None if info.is_required() else info.get_default(call_default_factory=True)
        flag = str(extra.get(FLAG_KEY) or "--" + name.replace("_", "-"))
        out.append(
            NodeOption(
                field=name,
                flags=(flag, *aliases),
                env=prefix + name.upper(),
                type=_without_none(info.annotation),
                default=default,
                description=info.description or "",
                panel=str(panel) if panel is not None else None,
                hidden=bool(extra.get(HIDDEN_KEY, False)),
            )
        )
    return tuple(out)


class SettingsError(ValueError):
    """The settings cannot be built; ``problems`` are the lines to print, one per problem."""

    def __init__(self, problems: Iterable[str]) -> None:
        self.problems = tuple(problems)
        super().__init__("; ".join(self.problems))


def _settings_classes(cls: type[BaseSettings] = BaseSettings) -> Iterator[type[BaseSettings]]:
    for sub in cls.__subclasses__():
        yield sub
        yield from _settings_classes(sub)


def nested_prefixes(settings_cls: type[BaseSettings]) -> tuple[str, ...]:
    """The longer ``env_prefix`` of the other settings classes that start with this one's
    (``BEVSPLIT_PROFILE_SHOW_`` under ``BEVSPLIT_PROFILE_``): their variables are theirs."""
    prefix = env_prefix(settings_cls)
    found = {env_prefix(c) for c in _settings_classes()}
    return tuple(sorted(p for p in found if p != prefix and p.startswith(prefix)))


def unknown_environment(settings_cls: type[BaseSettings], environ: Mapping[str, str]) -> list[str]:
    """One line per ``<env_prefix>*`` variable in ``environ`` that names no field, with the
    closest field's variable as a suggestion. Matched without case, as pydantic reads them. A
    variable under another command's longer prefix (:func:`nested_prefixes`) is that command's."""
    prefix = env_prefix(settings_cls)
    known = {o.env[len(prefix) :] for o in node_options(settings_cls)}
    others = nested_prefixes(settings_cls)
    lines = []
    for key in sorted(environ):
        name = key.upper()
        if not name.startswith(prefix) or name[len(prefix) :] in known:
            continue
        if name.startswith(others):
            continue
        close = difflib.get_close_matches(name[len(prefix) :], sorted(known), n=1)
        hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
        lines.append(f"unknown environment variable {key}{hint}")
    return lines


def _env_value(environ: Mapping[str, str], env: str) -> tuple[str, str] | None:
    for key, value in environ.items():
        if key.upper() == env:
            return key, value
    return None


def _problem(
    error: Mapping[str, Any],
    options: Mapping[str, NodeOption],
    given: Mapping[str, Any],
    environ: Mapping[str, str],
) -> str:
    """One pydantic error as ``SOURCE: message (got VALUE)``, SOURCE the flag or the variable."""
    msg = str(error["msg"])
    if error.get("type") == "value_error":
        msg = msg.removeprefix("Value error, ")
    loc = error.get("loc") or ()
    opt = options.get(str(loc[0])) if loc else None
    if opt is None:
        return f"{'.'.join(str(x) for x in loc)}: {msg}" if loc else msg
    if opt.field in given:
        return _located(opt.flag, msg, _short.repr(given[opt.field]), flag=opt.flag)
    found = _env_value(environ, opt.env)
    if found is not None:
        return _located(found[0], msg, _short.repr(found[1]), flag=opt.flag)
    return msg if msg.startswith(opt.flag) else f"{opt.flag}: {msg}"


def _located(source: str, msg: str, value: str, *, flag: str) -> str:
    """``SOURCE: msg (got VALUE)``, without saying twice what ``msg`` says already (a validator's
    message that starts with the flag, or that names the value it got)."""
    head = msg if source == flag and msg.startswith(flag) else f"{source}: {msg}"
    return head if "got " in msg else f"{head} (got {value})"


def settings_from_cli(settings_cls: type[S], values: Mapping[str, Any]) -> S:
    """The settings from parsed flags (None: not given) over the environment and the defaults.

    Raises :class:`SettingsError` for an unknown ``<env_prefix>*`` variable (one problem each)
    or a value pydantic rejects (one problem naming the flag or variable it came from).
    """
    environ = dict(os.environ)
    unknown = unknown_environment(settings_cls, environ)
    if unknown:
        raise SettingsError(unknown)
    options = {o.field: o for o in node_options(settings_cls)}
    given = {k: v for k, v in values.items() if k in options and v is not None}
    try:
        return settings_cls(**given)
    except ValidationError as exc:
        problems = [_problem(e, options, given, environ) for e in exc.errors()]
        raise SettingsError(["; ".join(problems)]) from None


def _from_command_line(ctx: typer.Context, name: str) -> bool:
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def node_command(
    settings_cls: type[S], node: str
) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Decorator: ``body(settings, **extra)`` becomes a typer command with one flag per settings
    field, followed by ``body``'s own extra parameters (typer arguments and options, as in any
    command; a parameter ``ctx`` gets the command's :class:`typer.Context`).

    The command builds the settings with :func:`settings_from_cli`; a problem prints
    ``<node>: <problem>`` on stderr, one line each, and exits with code 2.
    """
    options = node_options(settings_cls)
    fields = {o.field for o in options}

    def decorate(body: Callable[..., None]) -> Callable[..., None]:
        extras = [
            p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
            for p in list(inspect.signature(body, eval_str=True).parameters.values())[1:]
        ]
        wants_ctx = any(p.name == "ctx" for p in extras)
        extras = [p for p in extras if p.name != "ctx"]
        clash = (fields | {"ctx"}) & {p.name for p in extras}
        if clash:
            raise ValueError(f"{body.__name__}: parameters {sorted(clash)} shadow settings fields")

        def command(ctx: typer.Context, **values: Any) -> None:
            given = {f: values[f] for f in fields if _from_command_line(ctx, f)}
            try:
                settings = settings_from_cli(settings_cls, given)
            except SettingsError as exc:
                for line in exc.problems[:-1]:
                    typer.echo(f"{node}: {line}", err=True)
                fail(exc.problems[-1], node)
            passed = {p.name: values[p.name] for p in extras}
            body(settings, **passed, **({"ctx": ctx} if wants_ctx else {}))

        context = inspect.Parameter(
            "ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context
        )
        params = [context] + [o.parameter() for o in options] + extras
        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params}
        command.__name__ = body.__name__
        command.__qualname__ = body.__qualname__
        command.__doc__ = body.__doc__
        command.__module__ = body.__module__
        command.__node_settings__ = settings_cls  # type: ignore[attr-defined]
        return command

    return decorate
