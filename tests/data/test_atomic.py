import json

import pytest

from torchrl_riskworld.data.atomic import write_json_atomic, write_text_atomic


def test_json_is_sorted_and_byte_identical(tmp_path):
    path = tmp_path / "deep" / "a.json"
    write_json_atomic(path, {"b": 1, "a": [2, None]})
    first = path.read_bytes()
    write_json_atomic(path, {"a": [2, None], "b": 1})
    assert path.read_bytes() == first and json.loads(first) == {"a": [2, None], "b": 1}


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "a.txt"
    write_text_atomic(path, "old")

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("os.replace", broken)
    with pytest.raises(OSError, match="disk full"):
        write_text_atomic(path, "new")
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]
