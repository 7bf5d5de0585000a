"""tools/perf/workers.py's summary of rounds (the benches themselves are the CLI's, tested
elsewhere): medians over the rounds both K ran, their ratio, each round's ratio."""

from helpers import benchmark_script


def _workers():
    return benchmark_script("workers", "tools/perf")


def _rec(profile, busy, r, k, s):
    return {"profile": profile, "busy": busy, "round": r, "workers": k, "wall_s": s}


def test_summary_medians_ratio_and_rounds():
    # a round cut off before K = 2 ran: left out
    recs = [
        _rec("smoke", True, 0, 1, 30.0),
        _rec("smoke", True, 0, 2, 20.0),
        _rec("smoke", True, 1, 2, 25.0),
        _rec("smoke", True, 1, 1, 20.0),
        _rec("smoke", True, 2, 1, 40.0),
        _rec("smoke", True, 2, 2, 16.0),
        _rec("smoke", False, 0, 1, 12.0),
        _rec("smoke", False, 0, 2, 8.0),
        _rec("smoke", True, 3, 1, 99.0),
    ]
    lines = _workers().summary(recs).splitlines()
    assert len(lines) == 3
    busy = lines[1].split()
    # K = 1: 30, 20, 40 -> 30; K = 2: 20, 25, 16 -> 20; rounds 1.50, 0.80, 2.50
    assert busy[:2] == ["smoke", "busy"] and float(busy[2]) == 30.0 and float(busy[3]) == 20.0
    assert busy[4] == "1.50x" and busy[5:] == ["1.50", "0.80", "2.50"]
    quiet = lines[2].split()
    assert quiet[1] == "quiet" and quiet[4] == "1.50x" and quiet[5:] == ["1.50"]
