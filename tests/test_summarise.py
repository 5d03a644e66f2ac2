"""benchmarks/summarise.py: one line per benchmark with its median, mean and extra_info; unreadable
files reported, not raised."""

import json

from script_loader import load_script


def test_a_line_per_benchmark_in_microseconds_with_extra_info(tmp_path, capsys):
    f = tmp_path / "b.json"
    f.write_text(json.dumps({"datetime": "2026-12-17T00:00:00", "benchmarks": [
        {"fullname": "benchmarks/test_x.py::test_cycle[cuda:0]", "stats": {"median": 2.5e-4, "mean": 3.0e-4, "rounds": 7},
         "extra_info": {"share_of_m1_cycle": 0.031}}]}))
    assert load_script("benchmarks/summarise.py").main([str(f), str(tmp_path / "missing.json")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"# {f}: 2026-12-17T00:00:00"
    line = out[1]
    assert line.startswith("test_cycle[cuda:0]")
    assert "median      250.0 us" in line and "mean      300.0 us" in line and "rounds 7" in line
    assert '"share_of_m1_cycle": 0.031' in line
    assert out[2].startswith(f"# {tmp_path / 'missing.json'}: unreadable")
