"""The docs stay true: PROTOCOL.md lists every message's fields in wire order."""

import dataclasses
import re
from pathlib import Path

import pytest

from swarm.protocol import MESSAGES

DOC = (Path(__file__).parent.parent / "docs" / "PROTOCOL.md").read_text(encoding="utf-8")


def documented_fields(name: str) -> list[str]:
    section = re.search(rf"^### {name}\n(.*?)(?=^### |^## |\Z)", DOC, re.S | re.M)
    assert section, f"PROTOCOL.md has no section for {name}"
    rows = re.findall(r"^\| (\w+) \| ", section.group(1), re.M)
    return [r for r in rows if r != "field"]


@pytest.mark.parametrize("cls", MESSAGES.values(), ids=lambda c: c.__name__)
def test_every_message_is_documented_field_by_field(cls):
    assert documented_fields(cls.__name__) == [f.name for f in dataclasses.fields(cls)]
    assert f"kind {int(cls.KIND)}," in DOC.split(f"### {cls.__name__}\n", 1)[1].split("###")[0]
