"""What the project writes is strict JSON (issue 52 item 6): NaN and infinities as null, read
back as NaN where the field is a float that can be undefined (an IQM of three seeds)."""

import json
import math

from algos.core.io import NAN_FIELDS, read_json, write_json


def test_nan_is_written_as_null_and_read_back_as_nan(tmp_path):
    data = {"iqm": math.nan, "mean": 0.5, "ci_low": math.inf, "ceiling": None,
            "rows": [{"std": math.nan, "stopped_at": None}]}  # fmt: skip
    write_json(tmp_path / "a.json", data)
    text = (tmp_path / "a.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict
    back = read_json(tmp_path / "a.json", "")
    assert math.isnan(back["iqm"]) and math.isnan(back["ci_low"]) and back["mean"] == 0.5
    assert back["ceiling"] is None and back["rows"][0]["stopped_at"] is None  # not a float field
    assert math.isnan(back["rows"][0]["std"]) and {"iqm", "std"} <= NAN_FIELDS
    (tmp_path / "old.json").write_text('{"iqm": NaN}')  # a file from before
    assert math.isnan(read_json(tmp_path / "old.json", "")["iqm"])
