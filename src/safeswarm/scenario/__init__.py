"""Scenarios: what a landing world looks like, by built-in name or from a YAML file."""

from __future__ import annotations

from pathlib import Path

from safeswarm.errors import SafeSwarmError
from safeswarm.scenario.builtins import BUILTINS
from safeswarm.scenario.io import from_dict, load_yaml, to_dict, with_fields
from safeswarm.scenario.spec import Scenario

__all__ = ["Scenario", "load", "from_dict", "to_dict", "with_fields", "BUILTINS"]


def load(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a YAML file with the same fields."""
    text = str(name_or_path)
    if text in BUILTINS:
        return BUILTINS[text]().validate()
    if text.endswith((".yaml", ".yml")) or Path(text).exists():
        return load_yaml(text)
    raise SafeSwarmError(
        f"scenario {text!r}: unknown name and no such file; built-ins: {', '.join(BUILTINS)}"
    )
