"""The one YAML loader of the project: PyYAML's SafeLoader with YAML 1.2 floats.

PyYAML implements YAML 1.1, whose float pattern needs a dot and a signed
exponent: there ``1e12``, ``1.4e4``, ``1E-3`` and ``+2.5e3`` are strings, so a
drive file with ``stiffness_nm_per_rad: 1.4e4`` would be refused as "not a
number".  ``Loader`` resolves every spelling people write for a float (an
exponent with or without dot or sign, ``.5``, ``1_000.5``, ``.inf``, ``.nan``)
as a float; ints stay ints, quoted scalars stay strings.  Non-finite values do
load: the validators refuse them with the field named.

Every YAML file the project reads (scenario, drives, gains) goes through
``load_yaml``; ``dump_yaml`` writes files that it reads back unchanged.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

FLOAT_TAG = "tag:yaml.org,2002:float"
# YAML 1.2 core floats, plus YAML 1.1's underscores and base-60 (PyYAML constructs both).
FLOAT_PATTERN = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
    |[-+]?\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
_FLOAT_FIRST = list("-+0123456789.")


class Loader(yaml.SafeLoader):
    """SafeLoader whose implicit float resolver follows YAML 1.2 (see the module doc)."""


# The float resolver replaced in place, so the order against int/bool/null is kept.
Loader.yaml_implicit_resolvers = {
    first: [(tag, FLOAT_PATTERN if tag == FLOAT_TAG else regexp) for tag, regexp in resolvers]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
for _first in _FLOAT_FIRST:
    if not any(tag == FLOAT_TAG for tag, _ in Loader.yaml_implicit_resolvers.setdefault(_first, [])):
        Loader.yaml_implicit_resolvers[_first].append((FLOAT_TAG, FLOAT_PATTERN))


def load_yaml(text: str) -> Any:
    """``text`` parsed by ``Loader``; raises yaml.YAMLError on bad YAML.

    Scalars the constructors cannot build (a date 2001-13-45, an int of more
    than 4300 digits) and nesting deep enough to exhaust Python's recursion are
    reported as a YAMLError too, so callers need to catch one exception type only.
    """
    try:
        return yaml.load(text, Loader=Loader)  # noqa: S506 - Loader is a SafeLoader
    except yaml.YAMLError:
        raise
    except RecursionError as exc:
        raise yaml.YAMLError("nested too deeply") from exc
    except (ValueError, OverflowError) as exc:
        raise yaml.YAMLError(f"a value cannot be read: {exc}") from exc


def yaml_error_text(exc: yaml.YAMLError) -> str:
    """A YAML error on one line: 'line L, column C: problem (context)'."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = exc.problem or "invalid YAML"
        context = f" ({exc.context})" if exc.context else ""
        return " ".join(f"{where}{problem}{context}".split())
    return " ".join(str(exc).split()) or type(exc).__name__


class Dumper(yaml.SafeDumper):
    """SafeDumper that quotes every string ``Loader`` would read as another type ('1e3')."""


Dumper.yaml_implicit_resolvers = Loader.yaml_implicit_resolvers


def dump_yaml(doc: Any, **kwargs) -> str:
    """``doc`` as YAML that ``load_yaml`` reads back unchanged."""
    return yaml.dump(doc, Dumper=Dumper, **kwargs)
