"""docs/config.md is the page `evsim.config_reference` generates from the schemas; it names every
key of the schemas and of evsim's information models, and no key that does not exist."""

import dataclasses
import enum
import inspect
import re
import typing

import pytest

from evsim.config import SCENARIO_SCHEMAS, MarketConfig, NetworkConfig, OutputConfig
from evsim.information import AnnouncedDepartures, Revealed
from tests.conftest import ROOT


def _keys(schema, prefix=""):
    """The dotted keys of a schema, nested dataclasses flattened (``ev.p_max_kw``)."""
    hints = typing.get_type_hints(schema)
    out = set()
    for f in dataclasses.fields(schema):
        kind = hints[f.name]
        out |= _keys(kind, f"{prefix}{f.name}.") if dataclasses.is_dataclass(kind) else {prefix + f.name}
    return out


def _documented():
    """The keys in the first column of each table of docs/config.md, by section: a cell lists one
    or more keys in backticks; a key without a dot after the first takes the first's prefix
    (`storage.capacity_kwh`, `x0_kwh` is storage.x0_kwh)."""
    sections: dict[str, set[str]] = {}
    section = ""
    for line in (ROOT / "docs" / "config.md").read_text().splitlines():
        if line.startswith("## "):
            section = line[3:]
            sections[section] = set()
        elif line.startswith("| `") and section:
            names = re.findall(r"`([^`]+)`", line.split("|")[1])
            prefix = names[0].rsplit(".", 1)[0] + "." if "." in names[0] else ""
            sections[section] |= {n if "." in n or i == 0 else prefix + n for i, n in enumerate(names)}
    return sections


def test_every_key_is_documented_and_every_documented_key_exists():
    docs = _documented()
    section = {name.split()[0]: keys for name, keys in docs.items()}
    top = ({"seed"} | {f"market.{k}" for k in _keys(MarketConfig)} | {f"output.{k}" for k in _keys(OutputConfig)})
    assert section["Top"] == top
    scenario = set().union(*(_keys(schema) for schema in SCENARIO_SCHEMAS.values()))
    assert section["`scenario.*`"] == scenario, (sorted(scenario - section["`scenario.*`"]),
                                                 sorted(section["`scenario.*`"] - scenario))
    network = {f"network.{f.name}" for f in dataclasses.fields(NetworkConfig)}
    assert section["`network.*`"] == network
    information = {f"information.{name}" for model in (AnnouncedDepartures, Revealed)
                   for name, p in inspect.signature(model).parameters.items() if p.kind != p.VAR_KEYWORD}
    assert section["`information.*`"] == information


def test_the_page_is_the_one_the_schemas_generate():
    """`make docs` writes it; a field added, renamed or documented anew without regenerating fails."""
    from evsim.config_reference import config_page
    assert (ROOT / "docs" / "config.md").read_text() == config_page(), "run: python -m evsim.config_reference"


class _Colour(enum.StrEnum):
    red = "red"
    blue = "blue"


@dataclasses.dataclass
class _Documented:
    size_kw: float = 1.0
    """> 0 [kW]: the size."""
    colour: _Colour = _Colour.red
    """`red` or `blue`."""


@dataclasses.dataclass
class _Undocumented(_Documented):
    weight_kg: float = 2.0


@dataclasses.dataclass
class _ChoiceUnnamed(_Documented):
    colour: _Colour = _Colour.blue
    """red or blue, not in backticks."""


def test_the_generator_reads_docstrings_and_refuses_a_key_it_cannot_document():
    from evsim.config_reference import schema_rows
    assert schema_rows(_Documented, "x.") == [("x.size_kw", 1.0, "> 0 [kW]: the size"),
                                              ("x.colour", _Colour.red, "`red` or `blue`")]
    with pytest.raises(ValueError, match=r"_Undocumented.weight_kg has no docstring"):
        schema_rows(_Undocumented)
    with pytest.raises(ValueError, match=r"_ChoiceUnnamed.colour's docstring does not name \['red', 'blue'\]"):
        schema_rows(_ChoiceUnnamed)


def test_every_mechanism_parameter_is_documented():
    """Each key of conf/mechanism/*.yaml in a table of the mechanism's section of docs/mechanisms.md."""
    from omegaconf import OmegaConf
    page = (ROOT / "docs" / "mechanisms.md").read_text()
    sections = dict(re.findall(r"^## (.*?)\n(.*?)(?=^## |\Z)", page, re.S | re.M))
    for path in sorted((ROOT / "conf" / "mechanism").glob("*.yaml")):
        keys = set(OmegaConf.load(path)) - {"_target_"}
        section = next(body for title, body in sections.items() if f"`{path.stem}`" in title)
        rows = {n for line in section.splitlines() if line.startswith("| `")
                for n in re.findall(r"`([^`]+)`", line.split("|")[1])}
        assert keys <= rows, (path.stem, sorted(keys - rows))
