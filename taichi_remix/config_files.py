"""Reading, resolving and writing run configurations: presets, per-dataset YAML, CLI overrides.

Resolution order (later wins): dataclass defaults (:mod:`.config`) < preset (``full`` or ``lite``) < the
YAML chain of a dataset config (each file may name its parent with ``inherit_from``) <
``--set section.key=value``. Packaged configs live in ``taichi_remix/configs/``; ``--config`` takes one of
their names or a path to a YAML file.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from .config import Config, field_docs
from .config_checks import check_config
from .errors import UserError
from .io.atomic import write_text_atomic

CONFIG_DIR = Path(__file__).parent / "configs"
PRESETS = ("full", "lite")


def _sections() -> dict[str, type]:
    hints = typing.get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config)}


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + "|".join(map(str, typing.get_args(tp)))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {args[0].__name__}"
        return f"a list of {len(args)} numbers"
    return tp.__name__


def _coerce(value: Any, tp: Any) -> Any:
    """``value`` converted to type ``tp``; raises TypeError when it does not fit."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise TypeError
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise TypeError
        if len(args) == 2 and args[1] is Ellipsis:
            if not value:
                raise TypeError
            return tuple(_coerce(v, args[0]) for v in value)
        if len(value) != len(args):
            raise TypeError
        return tuple(_coerce(v, a) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise TypeError from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError
        return value
    raise TypeError


RENAMED_KEYS = {"ba.refuse": "ba.reintegrate"}
"""Keys of earlier versions and their names now (a config using one gets the new name in its error)."""


def _apply(cfg: Config, section: str, key: str, value: Any, source: str, sources: dict[str, str]) -> None:
    sections = _sections()
    if section not in sections:
        raise UserError(f"unknown config section '{section}' ({source}); sections: {', '.join(sections)}")
    sub = getattr(cfg, section)
    hints = typing.get_type_hints(type(sub))
    if key not in hints:
        renamed = RENAMED_KEYS.get(f"{section}.{key}")
        if renamed:
            raise UserError(f"config key '{section}.{key}' ({source}) is now '{renamed}'")
        raise UserError(f"unknown config key '{section}.{key}' ({source}); keys of {section}: "
                        f"{', '.join(hints)}")
    try:
        setattr(sub, key, _coerce(value, hints[key]))
        sources[f"{section}.{key}"] = source
    except TypeError:
        raise UserError(f"config key '{section}.{key}' expects {_type_name(hints[key])}, got "
                        f"{type(value).__name__} {value!r} ({source})") from None


def _apply_mapping(cfg: Config, data: Any, source: str, sources: dict[str, str]) -> None:
    if not isinstance(data, dict):
        raise UserError(f"a config file must map sections to keys, got {type(data).__name__}", path=source)
    for section, values in data.items():
        if section == "inherit_from":
            continue
        if not isinstance(values, dict):
            raise UserError(f"section '{section}' must map keys to values, got {values!r}", path=source)
        for key, value in values.items():
            _apply(cfg, str(section), str(key), value, source, sources)


def resolve_config_path(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    """A config file from a path (absolute, or relative to ``relative_to``) or a packaged config name."""
    candidates = [Path(name_or_path)]
    if relative_to is not None:
        candidates.insert(0, relative_to / name_or_path)
    for p in candidates:
        if p.is_file():
            return p
    packaged = CONFIG_DIR / f"{name_or_path}.yaml"
    if packaged.is_file():
        return packaged
    names = ", ".join(sorted(available_configs()))
    raise UserError(f"config '{name_or_path}' is neither a file nor a packaged config ({names})")


def dataset_config_for(layout: str, folder: Path) -> str | None:
    """The packaged config that suits a sequence: ``synthetic`` for the generator's output
    (``synthetic_exact`` when its ``scene.json`` says it was rendered without noise), else the layout's
    own (``tum``, ``replica``, ...), else None (the preset alone)."""
    scene = folder / "scene.json"
    if scene.is_file():
        try:
            noise = json.loads(scene.read_text(encoding="utf-8")).get("noise")
        except (OSError, ValueError, AttributeError):
            noise = None
        return "synthetic_exact" if noise == "none" else "synthetic"
    return layout if (CONFIG_DIR / f"{layout}.yaml").is_file() else None


def available_configs() -> list[str]:
    """Names of the packaged configs (presets and datasets)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def _load_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8-sig"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark else ""
        raise UserError(f"{where}not valid YAML ({getattr(e, 'problem', e)})", path=path) from None
    return {} if data is None else data


def _chain(path: Path) -> list[tuple[Path, dict]]:
    """[(file, data)] from the root ancestor down to ``path``, following ``inherit_from``."""
    chain: list[tuple[Path, dict]] = []
    seen: set[Path] = set()
    while True:
        resolved = path.resolve()
        if resolved in seen:
            raise UserError("inherit_from forms a cycle", path=path)
        seen.add(resolved)
        data = _load_yaml(path)
        if not isinstance(data, dict):
            raise UserError(f"a config file must be a mapping, got {type(data).__name__}", path=path)
        chain.insert(0, (path, data))
        parent = data.get("inherit_from")
        if parent is None:
            return chain
        path = resolve_config_path(str(parent), relative_to=path.parent)


def _is_preset(path: Path) -> bool:
    return path.parent.resolve() == CONFIG_DIR.resolve() and path.stem in PRESETS


def default_preset(arch: str) -> str:
    """The preset of a run that names neither --preset nor --config: lite on the CPU, full on a GPU.

    On 2 CPU cores the README's 60-frame room took 173 s with full and 102 s with lite, with the same
    mixed mesh (F1 0.899 against 0.898) and ATE (0.06 cm); full's extra mapping steps pay off where
    they are cheap.
    """
    return "lite" if arch == "cpu" else "full"


def load_config(preset: str | None = None, config: str | Path | None = None,
                overrides: typing.Sequence[str] = ()) -> Config:
    """Resolve a run's configuration.

    Args:
        preset: ``full`` or ``lite``; replaces the preset a config file inherits from. Default: the one
            the config file names, else ``full``.
        config: a packaged config name (e.g. ``replica``) or a YAML file path.
        overrides: ``section.key=value`` strings; values are parsed as YAML (``20``, ``0.5``, ``[8, 8, 6]``).

    Raises:
        UserError: an unknown preset, file, section or key, a value of the wrong type, or one outside its
            range (:mod:`.config_checks`; one line).
    """
    if preset is not None and preset not in PRESETS:
        raise UserError(f"unknown preset '{preset}' (choose {' or '.join(PRESETS)})")
    chain = _chain(resolve_config_path(config)) if config is not None else []
    if preset is not None or not chain or not _is_preset(chain[0][0]):
        base = _chain(resolve_config_path(preset or "full"))
        chain = base + [(p, d) for p, d in chain if not _is_preset(p)]
    cfg, sources = Config(), {}
    for path, data in chain:
        _apply_mapping(cfg, data, str(path), sources)
    for item in overrides:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise UserError(f"--set expects section.key=value, got '{item}'")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise UserError(f"--set {key}: value '{raw}' is not valid YAML") from None
        _apply(cfg, section, name, value, f"--set {item}", sources)
    check_config(cfg, sources)
    return cfg


def changed_keys(a: Config, b: Config) -> list[str]:
    """The ``section.key`` names whose values differ between two configs."""
    da, db = config_to_dict(a), config_to_dict(b)
    return [f"{s}.{k}" for s in da for k in da[s] if da[s][k] != db[s][k]]


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The config as plain YAML-able data (tuples become lists)."""
    def plain(v: Any) -> Any:
        return list(v) if isinstance(v, tuple) else v
    return {s: {k: plain(v) for k, v in dataclasses.asdict(getattr(cfg, s)).items()} for s in _sections()}


def format_config(cfg: Config, header: str = "") -> str:
    """The config as YAML with each field's docstring as a comment; loads back to the same config."""
    lines = [f"# {line}" for line in header.splitlines()]
    for section, values in config_to_dict(cfg).items():
        docs = field_docs(type(getattr(cfg, section)))
        lines.append(f"{section}:")
        for key, value in values.items():
            lines += [f"  # {line.strip()}" for line in (docs.get(key) or "").splitlines() or [""]]
            dumped = yaml.safe_dump({key: value}, default_flow_style=True, width=1000).strip()[1:-1]
            lines.append(f"  {dumped}")
    return "\n".join(lines) + "\n"


def write_config(cfg: Config, path: str | Path, header: str = "") -> None:
    """Write the resolved config (with field docs as comments) to ``path`` atomically."""
    write_text_atomic(path, format_config(cfg, header))
