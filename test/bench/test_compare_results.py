"""bench.compare_results: timings left out, every other value compared, NaN equal to NaN."""

import json

from bench.compare_results import differences, main, strip


def test_timings_are_left_out_and_values_compared():
    a = {"wall_s": 3.0, "rows": [{"r1": 0.5, "cpu": 1}], "n": float("nan")}
    b = {"wall_s": 9.0, "rows": [{"r1": 0.5, "cpu": 2}], "n": float("nan")}
    assert differences(strip(a), strip(b)) == []
    b["rows"][0]["r1"] = 0.25
    assert differences(strip(a), strip(b)) == [".rows[0].r1: 0.5 != 0.25"]
    assert differences({"x": [1, 2]}, {"x": [1]}) == [".x: 2 items != 1"]
    assert differences({"x": 1}, {"x": 1.0}) == [".x: 1 != 1.0"]


def test_the_command_exits_1_on_a_difference(tmp_path, capsys):
    (tmp_path / "a.json").write_text(json.dumps({"summary": {"r1": 0.1}, "elapsed": 1}))
    (tmp_path / "b.json").write_text(json.dumps({"summary": {"r1": 0.1}, "elapsed": 2}))
    (tmp_path / "c.json").write_text(json.dumps({"summary": {"r1": 0.2}}))
    assert main([str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    assert "identical" in capsys.readouterr().out
    assert main([str(tmp_path / "a.json"), str(tmp_path / "c.json")]) == 1
    assert ".summary.r1: 0.1 != 0.2" in capsys.readouterr().out
