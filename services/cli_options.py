"""The flags of `cbrlhf train` and `cbrlhf run`, made from ExperimentOptions and
PipelineOptions (services/run_options.py): the options are declared there once, and this
adapter turns the models' fields into typer options."""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable
from typing import Annotated

import typer
from pydantic import ValidationError

from cbrlhf.run_options import ExperimentOptions, GivenFlags, PipelineOptions, flag_name


def _flag(name: str, field) -> inspect.Parameter:
    """A typer option for one field: --name (--set for the overrides, --name/--no-name for a
    switch, plus any aliases the field lists)."""
    help_text = field.description
    aliases = (field.json_schema_extra or {}).get("aliases", [])
    if name == "overrides":
        option = typer.Option("--set", help=help_text)
        annotation, default = list[str] | None, None
    elif field.annotation is bool:
        dash = name.replace("_", "-")
        option = typer.Option(f"--{dash}/--no-{dash}", help=help_text)
        annotation, default = bool, field.default
    else:
        option = typer.Option(flag_name(name), *aliases, help=help_text)
        annotation, default = field.annotation, field.default
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default,
                             annotation=Annotated[annotation, option])


def _options(model, values: dict, fail: Callable[[str], None]):
    """The model from flag values; an invalid one ends the command naming its flag."""
    try:
        return model(**values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = str(first["loc"][0]) if first["loc"] else "options"
        flag = "--set" if where == "overrides" else flag_name(where)
        fail(f"{flag}: {first['msg'].removeprefix('Value error, ')}")


# Flags every experiment command has beside ExperimentOptions: which task and algorithm
# (a sweep's axes, an experiment record's fields) and where torch runs.
COMMON_FLAGS = [
    inspect.Parameter("env", inspect.Parameter.KEYWORD_ONLY, default="Swimmer", annotation=Annotated[
        str, typer.Option(help="Task: Walker2d, HalfCheetah, Hopper or Swimmer.")]),
    inspect.Parameter("algorithm", inspect.Parameter.KEYWORD_ONLY, default="cb-rlhf",
                      annotation=Annotated[str, typer.Option(
                          "--algorithm", "--algo",
                          help="cb-rlhf, safe-rlhf, parl, pebble; the upper bounds sac, sac-lag.")]),
    inspect.Parameter("device", inspect.Parameter.KEYWORD_ONLY, default="auto", annotation=Annotated[
        str, typer.Option(help="Where torch runs: auto (cuda when available), cpu or cuda.")]),
]


def experiment_flags(fail: Callable[[str], None]):
    """Give a typer command the experiment flags (COMMON_FLAGS and ExperimentOptions'), and
    PipelineOptions' when it has a `pipeline` parameter; it receives `cfg`, the validated
    ExperimentConfig, `options` and `pipeline`. A command with a `given` parameter receives
    the flags as given (GivenFlags), and with `resume` set no `cfg`: a resume builds its
    settings on the checkpoint's. A value that cannot work ends the command with
    `fail(message)`, never a traceback."""
    from cbrlhf_core.config import ConfigError

    def decorate(command):
        signature = inspect.signature(command)
        hints = typing.get_type_hints(command, include_extras=True)  # "from __future__" strings
        models = {"options": ExperimentOptions}
        if "pipeline" in signature.parameters:
            models["pipeline"] = PipelineOptions
        own = [p.replace(annotation=hints.get(p.name, p.annotation),
                         kind=inspect.Parameter.KEYWORD_ONLY)
               for p in signature.parameters.values() if p.name not in ("cfg", "given", *models)]
        flags = COMMON_FLAGS + [_flag(n, f) for model in models.values()
                                for n, f in model.model_fields.items()]

        def wrapper(ctx: typer.Context, **kwargs):
            # typer carries a click of its own: compare the sources by name
            given = {name for name in kwargs
                     if getattr(ctx.get_parameter_source(name), "name", "DEFAULT")
                     not in ("DEFAULT", "DEFAULT_MAP")}
            built = {}
            for param, model in models.items():
                values = {n: kwargs.pop(n) for n in model.model_fields}
                if "overrides" in values:
                    values["overrides"] = values["overrides"] or []
                built[param] = _options(model, values, fail)
            env, algorithm, device = (kwargs.pop(n) for n in ("env", "algorithm", "device"))
            cfg = None
            if "given" in signature.parameters:
                kwargs["given"] = GivenFlags(built["options"], env, algorithm, device,
                                             frozenset(given))
            if not ("given" in signature.parameters and kwargs.get("resume")):
                try:  # a resume builds on its checkpoint's settings instead (GivenFlags.on)
                    cfg = built["options"].config(env, algorithm, device=device)
                except (ConfigError, ValueError) as exc:
                    fail(str(exc))
            return command(cfg=cfg, **built, **kwargs)

        wrapper.__name__, wrapper.__doc__ = command.__name__, command.__doc__
        context = inspect.Parameter("ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                    annotation=typer.Context)  # which flags were given
        wrapper.__signature__ = signature.replace(parameters=[context] + flags + own)
        wrapper.__annotations__ = {p.name: p.annotation for p in [context] + flags + own}
        return wrapper

    return decorate
