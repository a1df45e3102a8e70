"""Documentation that states facts of the code: each is held equal to the code it describes."""

import re
import typing
from pathlib import Path

import msgspec

from common import messages
from common.zenoh_net import acl_table

ROOT = Path(__file__).resolve().parents[1]
HEADER_FIELDS = {"type", "v", "station", "epoch", "seq", "send_ns"}


def _table_rows(text: str, first_cell: str) -> list[list[str]]:
    """Cells of the markdown table rows whose first cell is one of `first_cell`'s words."""
    rows = []
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.strip().startswith("|") and cells[0] in first_cell.split():
            rows.append(cells)
    return rows


def test_readme_access_control_table_is_acl_table():
    rows = _table_rows((ROOT / "README.md").read_text(), "master copilot slave")
    table = {r[0]: r[1:] for r in rows if len(r) == 5}
    assert set(table) == {"master", "copilot", "slave"}
    for role, allowed in acl_table().items():
        for cell, column in zip(table[role], ("publish", "subscribe", "token", "watch"), strict=True):
            assert re.findall(r"`([^`]+)`", cell) == allowed[column], (role, column)


def test_messages_doc_matches_the_wire_schema():
    text = (ROOT / "docs" / "messages.md").read_text()
    v = messages.SCHEMA_VERSION
    assert text.splitlines()[0] == f"# Wire messages (schema version {v})"
    assert f'm["v"] == {v}' in text  # the example
    rows = {r[0].strip("`"): r for r in _table_rows(text, " ".join(f"`{t}`" for t in _tags()))}
    for cls in typing.get_args(messages.Message):
        tag = cls.__struct_config__.tag
        assert tag in rows, f"message type {tag!r} missing from docs/messages.md"
        row = " | ".join(rows[tag])
        for field in {f.name for f in msgspec.structs.fields(cls)} - HEADER_FIELDS:
            assert f"`{field}`" in row, f"{tag}.{field} missing from its row"
    reasons = re.search(r"Rejection reasons.*?:(.*?)\(dropped", text, re.S).group(1)
    assert set(re.findall(r"`([a-z_]+)`", reasons)) == set(messages.REJECT_REASONS)


def _tags() -> list[str]:
    return [cls.__struct_config__.tag for cls in typing.get_args(messages.Message)]
