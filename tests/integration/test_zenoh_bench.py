"""The transport benchmark runs and reports sane numbers (short run)."""

from __future__ import annotations

import itertools
import json

import pytest

from onboard.transport import bench

pytestmark = pytest.mark.integration


def test_bench_reports_codec_and_latency(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    rc = bench.main(["--json", str(out), "--base-port", "17560", "--count", "30", "--codec-count", "200"])
    assert rc == 0
    result = json.loads(out.read_text())
    # float64 (H, 2) arrays: one in an AdmmX, z and lambda for each of 4 neighbours in AdmmDuals
    arrays = {"AdmmX": 1, "AdmmDuals": 2 * 4}
    for name, signing in itertools.product(arrays, ("unsigned", "signed")):
        s = result["codec"][f"{name} {signing}"]
        assert 0 < s["median_us"] <= s["p95_us"] < 50_000
        array_bytes = arrays[name] * bench.HORIZON * 2 * 8
        assert array_bytes < s["bytes"] < array_bytes + 400  # little overhead besides
    for group in ("one_way_in_process", "one_way_rtt_half_cross_process"):
        for label in ("unsigned", "signed"):
            s = result[group][label]
            assert s["lost"] == 0
            assert 0 < s["median_us"] < 100_000  # loopback: well under 100 ms even on a loaded box
    printed = capsys.readouterr().out
    assert "encode+decode AdmmX signed" in printed and "one way in process" in printed
