"""qgait.config: one builder of dataclasses from configuration tables, checking every key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from qgait.config import build_dataclass, load_overrides, load_section, load_sections, parse_override
from qgait.errors import InputError


@dataclass(frozen=True)
class Inner:
    gain: float
    count: int = 1


@dataclass(frozen=True)
class Outer:
    name: str
    ratio: float = 0.5
    flag: bool = False
    pair: tuple[float, float] = (0.0, 1.0)
    many: tuple[int, ...] = ()
    inner: Inner = field(default_factory=lambda: Inner(2.0))
    where: Path | None = None


def build(table, **kw):
    return build_dataclass(Outer, table, source="f.toml", section="s", **kw)


def test_values_are_converted_to_their_fields_types():
    o = build({"name": "a", "ratio": 1, "pair": [2, 3], "many": [1, 2, 3], "inner": {"gain": 4}, "where": "x"})
    assert o == Outer("a", 1.0, False, (2.0, 3.0), (1, 2, 3), Inner(4.0, 1), Path("x"))
    assert isinstance(o.ratio, float) and isinstance(o.inner.gain, float)


@pytest.mark.parametrize("table, message", [
    ({"name": "a", "ratoi": 1.0}, r"f\.toml: \[s\] has unknown key\(s\) \['ratoi'\]"),
    ({}, r"f\.toml: \[s\] is missing required key\(s\) \['name'\]"),
    ({"name": 3}, r"\[s\] name = 3: expected a string"),
    ({"name": "a", "ratio": "big"}, r"\[s\] ratio = 'big': expected a number"),
    ({"name": "a", "ratio": True}, r"\[s\] ratio = True: expected a number"),
    ({"name": "a", "flag": 1}, r"\[s\] flag = 1: expected true or false"),
    ({"name": "a", "pair": [1.0]}, r"\[s\] pair = \[1.0\]: expected 2 values"),
    ({"name": "a", "many": [1, 2.5]}, r"\[s\] many\[1\] = 2.5: expected an integer"),
    ({"name": "a", "inner": {"gain": 1.0, "cnt": 2}}, r"\[s\.inner\] has unknown key\(s\) \['cnt'\]"),
    ({"name": "a", "inner": {"count": 2}}, r"\[s\.inner\] is missing required key\(s\) \['gain'\]"),
    ({"name": "a", "inner": 3}, r"\[s\] inner = 3: expected a table of Inner values"),
])
def test_a_bad_table_names_file_section_and_key(table, message):
    with pytest.raises(InputError, match=message):
        build(table)


def test_a_base_fills_the_keys_left_out_and_nested_tables_build_over_it():
    base = Outer("b", inner=Inner(5.0, 7))
    o = build({"ratio": 0.25, "inner": {"count": 9}}, base=base)
    assert o == Outer("b", 0.25, inner=Inner(5.0, 9))


def test_given_values_are_not_settable_from_the_table():
    assert build({"name": "a"}, given={"ratio": 0.1}).ratio == 0.1
    with pytest.raises(InputError, match=r"unknown key\(s\) \['ratio'\] \(ratio set elsewhere\)"):
        build({"name": "a", "ratio": 0.2}, given={"ratio": 0.1})


def test_an_explicit_nested_class_where_the_annotation_does_not_name_one():
    @dataclass(frozen=True)
    class Loose:
        inner: object = None

    o = build_dataclass(Loose, {"inner": {"gain": 1.0}}, source="f.toml", section="s", nested={"inner": Inner})
    assert o.inner == Inner(1.0)


def test_load_section_and_load_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[s]\nname = "z"\npair = [4, 5]\n[s.inner]\ngain = 3\n')
    assert load_section(path, "s", Outer("a")) == Outer("z", pair=(4.0, 5.0), inner=Inner(3.0))
    assert load_section(path, "other", Outer("a")) == Outer("a")
    with pytest.raises(InputError, match=r"\[s\.inner\] is a nested table"):
        load_overrides(path, "s", {"name", "pair", "inner"})
    path.write_text('[s]\nname = "z"\npair = [4, 5]\n')
    assert load_overrides(path, "s", {"name", "pair"}) == {"name": "z", "pair": (4, 5)}
    with pytest.raises(InputError, match=r"c\.toml\.missing: configuration file not found"):
        load_section(tmp_path / "c.toml.missing", "s", Outer("a"))


def test_parse_override():
    assert parse_override("s.ratio=0.25") == ("s", "ratio", 0.25)
    assert parse_override("s.pair = [1, 2]") == ("s", "pair", [1, 2])
    assert parse_override("s.name=word") == ("s", "name", "word")
    for bad in ("s=1", "ratio", ".x=1", "s.=1"):
        with pytest.raises(InputError, match="must look like section.key=value"):
            parse_override(bad)


def test_load_sections(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[outer]\nname = "z"\n[inner]\ngain = 3\n')
    sections = {"outer": Outer, "inner": Inner}
    got = load_sections(path, sections, ["inner.count=4", "outer.ratio=1"])
    assert got == {"outer": Outer("z", ratio=1.0), "inner": Inner(3.0, 4)}
    assert load_sections(None, {"inner": Inner}, bases={"inner": Inner(1.0)}) == {"inner": Inner(1.0)}
    with pytest.raises(InputError, match=r"c\.toml: unknown table\(s\) \['inner'\]"):
        load_sections(path, {"outer": Outer})
    with pytest.raises(InputError, match=r"override 'x.y=1': unknown section 'x'"):
        load_sections(path, sections, ["x.y=1"])
    with pytest.raises(InputError, match=r"c\.toml \+ overrides: \[inner\] count = 'many': expected an integer"):
        load_sections(path, sections, ["inner.count=many"])
