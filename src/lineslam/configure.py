"""The effective config, layered once for every entry point (CLI, jobs, ROS node):

    defaults ← the source kind's recommendations ← YAML file ← options

``build_config`` is the CLI's form (a source path, dotted options and ``--set`` strings);
``layered_config`` the general one. Imports are lazy: the CLI's start-up stays quick.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from lineslam.errors import ConfigError

if TYPE_CHECKING:
    from lineslam.config import Config


def dotted_overrides(pairs: dict[str, Any], keep_none: bool = False) -> dict[str, Any]:
    """``{"map.min_observations": 3}`` → ``{"map": {"min_observations": 3}}``. None means
    "not given" (a command-line option left out) unless ``keep_none``: an explicit
    ``--set key=null`` sets an optional value to None (e.g. turns an opt-in check off)."""
    from lineslam.config import set_dotted

    tree: dict[str, Any] = {}
    for key, value in pairs.items():
        if value is not None or keep_none:
            set_dotted(tree, key, value)
    return tree


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``--set section.key=value`` pairs (values parsed as YAML scalars)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        try:
            out[key.strip()] = yaml.safe_load(raw)
        except yaml.YAMLError:
            out[key.strip()] = raw
    return out


def layered_config(
    kind: str,
    config_file: Path | None = None,
    overrides: dict[str, Any] | None = None,
    source_path: Path | None = None,
    keep_source: bool = True,
) -> Config:
    """defaults ← recommendations for ``kind`` ← ``config_file`` ← ``overrides`` (nested).

    ``keep_source=False`` drops the recommendations' source section (the ROS node reads
    topics, not a file source).
    """
    from lineslam.config import load_config, merge_overrides
    from lineslam.sources.recommended import recommended_config, recommended_without_ids

    base = recommended_config(kind, source_path)
    if not keep_source:
        base.pop("source", None)
    config = load_config(config_file, overrides, base=base)
    without_ids = recommended_without_ids(kind)
    if not keep_source:
        without_ids.pop("source", None)
    if without_ids and not config.association.known:
        # Decided after the file and options: they say whether ids are used (and still win).
        config = load_config(config_file, overrides, base=merge_overrides(base, without_ids))
    return config


def build_config(
    config_file: Path | None,
    source_path: Path | None,
    options: dict[str, Any],
    sets: list[str] | None = None,
) -> tuple[Config, str]:
    """The effective Config for a source: defaults ← the source kind's recommendations ← file ←
    command-line options. Returns (config, source kind)."""
    from lineslam.config import merge_overrides
    from lineslam.sources import guess_kind

    overrides = merge_overrides(
        dotted_overrides(parse_set(sets), keep_none=True), dotted_overrides(options)
    )
    kind = overrides.get("source", {}).get("kind", "auto")
    if kind == "auto":
        kind = guess_kind(source_path)
    return layered_config(kind, config_file, overrides, source_path), kind
