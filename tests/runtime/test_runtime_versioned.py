"""The one reader of versioned JSON files: any format gets the same one-line errors naming the file and the fix."""
from __future__ import annotations

import json

import msgspec
import pytest

from edgebc.runtime import versioned
from edgebc.runtime.errors import EdgeBCError


class LayoutError(EdgeBCError):
    pass


class Town(msgspec.Struct, forbid_unknown_fields=True):
    format: str
    format_version: int
    stop_signs: list[int] = []


def _read(path):
    return versioned.read_versioned(
        path, Town, format="edgebc.town", versions=(1, 2), error=LayoutError, fix="fix the layout file"
    )


@pytest.mark.parametrize(
    "text, want",
    [
        ('{"format": "edgebc.town", "format_version": 1, "stop_sings": [1]}', "unknown field `stop_sings`"),
        ('{"format": "edgebc.town", "format_version": 99}', "format_version 99 is not supported (this edgebc reads "
                                                             "version 1, 2)"),
        ('{"format": "edgebc.town", "format_version": true}', "format_version True is not supported"),
        ('{"format": "edgebc.suite", "format_version": 1}', "format is 'edgebc.suite', expected 'edgebc.town'"),
        ('{"format": "edgebc.town", "format_version": 2, "stop_signs": ["a"]}',
         "stop_signs[0]: expected `int`, got `str`"),
        ("[]", "must hold a JSON object, not list"),
        ("{", "is not valid JSON"),
    ],
)
def test_bad_versioned_file_is_one_line_with_the_file_and_the_fix(text, want, tmp_path):
    p = tmp_path / "town.json"
    p.write_text(text)
    with pytest.raises(LayoutError) as e:
        _read(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and want in msg and msg.endswith("fix the layout file") and "\n" not in msg


def test_good_file_reads_into_the_schema(tmp_path):
    p = tmp_path / "town.json"
    p.write_text(json.dumps({"format": "edgebc.town", "format_version": 2, "stop_signs": [3, 4]}))
    assert _read(p).stop_signs == [3, 4]


def test_missing_folder_and_oversized_files_are_refused_before_reading(tmp_path):
    with pytest.raises(LayoutError, match="not found"):
        _read(tmp_path / "none.json")
    with pytest.raises(LayoutError, match="not a regular file"):
        _read(tmp_path)
    big = tmp_path / "big.json"
    big.write_bytes(b" " * 100)
    with pytest.raises(LayoutError, match="more than the 10 a big.json may have"):
        versioned.read_bytes(big, error=LayoutError, fix="x", limit=10)
