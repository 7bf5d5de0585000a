"""benchmarks/registration_check.py: its counts of accepted, refused and silently wrong
registrations, from crafted rows."""

from air_embodied.perception import AcceptPolicy


def test_the_benchmark_counts_silent_failures_and_refusals_from_recorded_rows(capsys):
    from helpers import benchmark_script

    bench = benchmark_script("registration_check")
    fit = lambda err, score, fitness=0.9, plausible=True: {
        "fitness": fitness,
        "plausible": plausible,
        "error_mm": err,
        "error_deg": err,
        "score": score,
        "depth_share": score,
        "silhouette_iou": score,
        "colour_share": 1.0,
        "ncc": None,
        "pixels": 100,
    }
    row = lambda seed, fits: {
        "object": "o",
        "planner": "p",
        "seed": seed,
        "manipulation": 1,
        "fits": fits,
        "icp_error_mm": 0.0,
        "icp_error_deg": 0.0,
    }
    rows = [
        row(0, [fit(0.1, 0.8), fit(90.0, 0.2)]),  # right and trusted
        row(1, [fit(10.0, 0.7), fit(0.1, 0.3)]),  # wrong and trusted: a silent failure
        row(2, [fit(0.1, 0.6), fit(45.0, 0.58)]),  # a near-tie: refused
        row(3, [fit(0.1, 0.8, fitness=0.1)]),  # ICP fitness too low: refused
    ]
    s = bench.report(rows, AcceptPolicy(min_score=0.5, min_margin=0.1, min_fitness=0.3))
    assert (
        s["registrations"] == 4
        and s["accepted_outside"] == 1
        and s["refused"] == 0.5
        and s["within_5mm_3deg_accepted"] == 0.25
    )
    assert "1 accepted outside" in capsys.readouterr().out
