"""The README's "Reading the code" table names functions a student can open: every
`module.name` it gives exists in that module of pppo_lite (a moved or renamed function fails
here instead of leaving the map stale)."""
import importlib
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def table_names() -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Reading the code", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("|")]
    names = []
    for row in rows:
        where = row.strip("|").split("|")[-1]
        names += re.findall(r"`([a-z_]+(?:\.[A-Za-z_]+)+)`", where)
    return names


def test_the_table_names_many_functions():
    assert len(table_names()) >= 30


@pytest.mark.parametrize("dotted", table_names())
def test_every_name_in_the_table_exists(dotted):
    module, *attrs = dotted.split(".")
    obj = importlib.import_module(f"pppo_lite.{module}")
    for attr in attrs:
        assert hasattr(obj, attr), f"README names {dotted}, but {obj.__name__} has no {attr!r}"
        obj = getattr(obj, attr)
