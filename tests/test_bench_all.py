"""``aqf bench all``: the parts run and land in one JSON with the machine facts; bad parts are refused."""

import json

from aqf.cli import main
from small import SMALL_MODEL


def test_bench_all_writes_one_json_with_every_requested_part(tmp_path, capsys):
    out = tmp_path / "all.json"
    sets = sum((["--set", s] for s in SMALL_MODEL + ["eval.closed_loop.max_new_tokens=4"]), [])
    assert main(["bench", "all", "--quick", "--parts", "sim,serve", "--json", str(out)] + sets) == 0
    res = json.loads(out.read_text())
    assert set(res["seconds"]) == {"sim", "serve"} and res["quick"] is True
    assert res["machine"]["cores"] >= 1 and "accelerator" in res["machine"]
    assert res["sim"]["render_fps_224"] > 0 or res["sim"]["render_fps_128"] > 0
    s = res["serve"]
    assert (
        s["requests"] == 5 and 0 < s["in_process_ms_p50"] and s["raw_round_trip_ms_p95"] >= s["raw_round_trip_ms_p50"]
    )
    assert s["png_request_bytes"] < s["raw_request_bytes"]  # a real frame compresses
    # the hop is the round trip minus the server's own inference time, both measured per request
    assert 0 < s["server_inference_ms_p50"] and s["raw_overhead_ms_p50"] < s["raw_round_trip_ms_p50"]
    assert s["compiled"] is False and set(s["targets_met"]) == {"raw_overhead_ms_p50"}
    text = capsys.readouterr().out
    assert "serve" in text and "raw_round_trip_ms_p50" in text and "wrote" in text


def test_bench_all_refuses_an_unknown_part(capsys):
    assert main(["bench", "all", "--parts", "sim,warp"]) == 2
    assert "unknown benchmark part(s) warp" in capsys.readouterr().err
