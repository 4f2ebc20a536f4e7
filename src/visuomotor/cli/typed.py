"""Command lines generated from the typed configs (tyro): every field of a command's config is a flag with
its doc and default, nested groups are dotted flags (``--learner.kl-step``), and ``--config FILE`` sets
defaults from a JSON object of fields (or from a run folder's ``config.json``) that the flags then override.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Any

import tyro

from visuomotor import jsonfile

#: The flag that names a JSON file of settings (read before the other flags, which override it).
CONFIG_FLAG = "--config"


@dataclasses.dataclass
class Options:
    """The flags of every generated command besides its settings (subclassed per command)."""

    #: A JSON file of settings (an object of this command's fields, or a run folder's config.json): the
    #: defaults that the other flags override.
    config_file: Annotated[str | None, tyro.conf.arg(name="config", metavar="FILE")] = None


@dataclasses.dataclass(frozen=True)
class Alias:
    """A flag kept for scripts that is another spelling of a generated one (``--lambda`` for ``--lam``)."""

    flag: str
    tokens: tuple[str, ...]
    #: The value is split at this into the generated flag's values (``--position 0.02,-0.04``).
    split: str | None = None


def flag_value(argv: Sequence[str], flag: str) -> str | None:
    """The value of the last ``flag VALUE`` or ``flag=VALUE`` in ``argv`` (``None`` when absent)."""
    return _take_value(list(argv), flag)


def _take_value(argv: list[str], flag: str) -> str | None:
    """Remove ``flag VALUE`` or ``flag=VALUE`` from ``argv``; the last one given wins."""
    value = None
    i = 0
    while i < len(argv):
        if argv[i] == flag:
            if i + 1 >= len(argv):
                raise ValueError(f"{flag} takes a value")
            value = argv[i + 1]
            del argv[i : i + 2]
        elif argv[i].startswith(flag + "="):
            value = argv[i].partition("=")[2]
            del argv[i]
        else:
            i += 1
    return value


def field_type(cls: type, dotted: str) -> Any:
    """The type of ``cls``'s field ``dotted`` (``learner.kl_step``); a ``ValueError`` naming the known
    fields when there is none."""
    head, _, rest = dotted.partition(".")
    hints = typing.get_type_hints(cls)
    if head not in hints or not any(f.name == head for f in dataclasses.fields(cls)):
        known = sorted(f.name for f in dataclasses.fields(cls))
        raise ValueError(f"unknown setting {dotted!r}; {cls.__name__} has {known}")
    kind = hints[head]
    if rest:
        if not dataclasses.is_dataclass(kind):
            raise ValueError(f"unknown setting {dotted!r}: {head} is not a group of settings")
        return field_type(typing.cast(type, kind), rest)
    return kind


def parse_bool(raw: str) -> bool:
    """``true/false``, ``yes/no``, ``on/off``, ``1/0`` (any case); anything else is an error, never False."""
    value = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False, "off": False}
    if raw.lower() not in value:
        raise ValueError(f"{raw!r} is not a boolean")
    return value[raw.lower()]


def set_tokens(cls: type, pair: str) -> list[str]:
    """``FIELD=VALUE`` as the generated flags that set it (``costs.l2=3`` -> ``--costs.l2 3``)."""
    key, sep, raw = pair.partition("=")
    if not sep:
        raise ValueError(f"--set takes FIELD=VALUE, got {pair!r}")
    kind = field_type(cls, key)
    if dataclasses.is_dataclass(kind):
        raise ValueError(f"--set {key}: a group of settings; set one of its fields ({key}.FIELD=VALUE)")
    group, _, name = key.rpartition(".")
    flag = "--" + (group + "." if group else "") + name.replace("_", "-")
    if kind is bool:
        try:
            on = parse_bool(raw)
        except ValueError as err:
            raise ValueError(f"--set {key}: {err}") from err
        return [flag] if on else ["--" + (group + "." if group else "") + "no-" + name.replace("_", "-")]
    return [flag, raw]


def _merge(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        out[key] = _merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), dict) else value
    return out


def _check_keys(cls: type, values: Mapping[str, Any], where: str, prefix: str = "") -> None:
    """Every key a field of ``cls`` (groups recursively), every scalar of its field's type."""
    from visuomotor.configs import check_fields

    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in values.items():
        if key not in names:
            raise ValueError(f"{where}: unknown setting {prefix + key!r}; {cls.__name__} has {sorted(names)}")
        kind = hints[key]
        if dataclasses.is_dataclass(kind) and isinstance(value, Mapping):
            _check_keys(typing.cast(type, kind), value, where, prefix + key + ".")
    check_fields(cls, dict(values), where)


def load_config_file(path: str, cls: type) -> dict[str, Any]:
    """The settings in ``path``: a JSON object of ``cls``'s fields, or a run folder's ``config.json``
    (its ``train`` section); unknown fields are an error naming them."""
    try:
        doc = jsonfile.read(path)
    except OSError as exc:
        raise ValueError(f"{CONFIG_FLAG} {path}: cannot read it ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise ValueError(f"{CONFIG_FLAG} {exc}") from exc
    if isinstance(doc, dict) and "format_version" in doc and isinstance(doc.get("train"), dict):
        doc = doc["train"]
    if not isinstance(doc, dict):
        raise ValueError(f"{CONFIG_FLAG} {path}: a JSON object of settings, got {type(doc).__name__}")
    _check_keys(cls, doc, f"{CONFIG_FLAG} {path}")
    return doc


def parse(
    cls: type,
    options: type,
    argv: Sequence[str],
    *,
    prog: str,
    description: str,
    defaults: Mapping[str, Any] | Callable[[Sequence[str], Mapping[str, Any]], Mapping[str, Any]] | None = None,
    aliases: Sequence[Alias] = (),
    set_flag: bool = False,
) -> tuple[Any, Any]:
    """Parse ``argv`` into ``(cls instance, options instance)``.

    Precedence, lowest first: ``cls``'s own defaults, ``defaults`` (a preset, or a function of the flags
    and the ``--config`` file's settings that gives one), the ``--config`` file, the flags. ``options``
    is a dataclass of the command's flags that are not settings (``--resume``, ``--quiet``); a field of
    it that names an alias or ``--set`` only documents it (it is translated first).
    """
    argv = list(argv)
    path = _take_value(argv, CONFIG_FLAG)
    from_file = load_config_file(path, cls) if path is not None else {}
    preset = defaults(argv, from_file) if callable(defaults) else defaults
    values = _merge(dict(preset or {}), from_file)
    by_flag = {a.flag: a for a in aliases}
    tokens: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        if set_flag and (tok == "--set" or tok.startswith("--set=")):
            pair = tok.partition("=")[2] if "=" in tok else (argv[i + 1] if i + 1 < len(argv) else "")
            tokens += set_tokens(cls, pair)
            i += 1 if "=" in tok else 2
            continue
        flag, eq, value = tok.partition("=")
        alias = by_flag.get(flag)
        if alias is not None and alias.split is not None:
            raw = value if eq else (argv[i + 1] if i + 1 < len(argv) else "")
            tokens += [*alias.tokens, *raw.split(alias.split)]
            i += 1 if eq else 2
            continue
        if alias is not None:
            tokens += [*alias.tokens, *([value] if eq else [])]
        else:
            tokens.append(tok)
        i += 1
    required = [
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and f.name not in values
    ]
    base = cls(**values, **dict.fromkeys(required, tyro.MISSING))
    command = dataclasses.make_dataclass(
        "Command",
        [
            ("config", Annotated[cls, tyro.conf.arg(name="")]),
            ("options", Annotated[options, tyro.conf.arg(name="")]),
        ],
    )
    parsed = tyro.cli(
        command,
        args=tokens,
        prog=prog,
        description=description,
        default=command(config=base, options=options()),
    )
    return parsed.config, parsed.options


@dataclasses.dataclass
class CollectOptions(Options):
    #: Record in N processes (the expert alone; the same file as one process writes).
    workers: int = 1
    #: No progress bar.
    quiet: bool = False


@dataclasses.dataclass
class TrainOptions(Options):
    #: Continue the run in --out from its last epoch.
    resume: bool = False
    #: No progress bar.
    quiet: bool = False


@dataclasses.dataclass
class EncoderOptions(TrainOptions):
    #: Spatial: the paper's linear decoder alone, no point templates (the same as --no-sprites).
    linear_decoder: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False


@dataclasses.dataclass
class PolicyOptions(TrainOptions):
    #: The weight of the attractor constraint (the same as --lam).
    lambda_: Annotated[float | None, tyro.conf.arg(name="lambda", metavar="L")] = None


@dataclasses.dataclass
class RLOptions(Options):
    #: Encoder folder for --state vision (else the pipeline trains one).
    encoder: str | None = None
    #: Write final distance, trials and cost curve here.
    json: str | None = None
    #: Video of the final controllers (.mp4 or .gif).
    video: str | None = None
    #: Vision: iterations of stage 1 (default: --iterations).
    stage1_iterations: int | None = None
    #: Vision: stage-2 rollouts with images per condition.
    image_rollouts: int = 10
    #: FIELD=VALUE, repeatable: the same as the dotted flag (--set learner.kl_step=2 is --learner.kl-step 2).
    set: Annotated[tuple[str, ...], tyro.conf.arg(metavar="FIELD=VALUE")] = ()
    #: No progress bar.
    quiet: bool = False


#: Flags kept for scripts, each another spelling of a generated one.
ALIASES = {
    "train-encoder": (Alias("--linear-decoder", ("--no-sprites",)),),
    "train-policy": (Alias("--lambda", ("--lam",)),),
}
