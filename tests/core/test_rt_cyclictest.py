"""cyclictest output parsing (canned output; the tool itself is not run here)."""

from __future__ import annotations

from hil.core.cyclictest import histogram_percentiles, parse_histogram

SAMPLE = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000000
000003 000600
000004 000300
000005 000090
000009 000009
000050 000000
# Total: 000001000
# Min Latencies: 00003
# Avg Latencies: 00004
# Max Latencies: 00169
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00412
"""


def test_parse_histogram() -> None:
    p = parse_histogram(SAMPLE)
    assert p["buckets"] == {3: 600, 4: 300, 5: 90, 9: 9}
    assert (p["total"], p["min"], p["avg"], p["max"], p["overflows"]) == (1000, 3, 4, 169, 1)


def test_percentiles_rank_overflows_at_the_max() -> None:
    s = histogram_percentiles(parse_histogram(SAMPLE))
    assert s["count"] == 1000
    assert s["p50"] == 3.0  # rank 500 of 1000
    assert s["p99"] == 5.0  # rank 990
    assert s["p999"] == 9.0  # rank 999
    assert s["max"] == 169.0
    more = parse_histogram(SAMPLE.replace("Overflows: 00001", "Overflows: 00005"))
    assert histogram_percentiles(more)["p999"] == 169.0  # rank 1003 of 1004: among the overflows


def test_empty_output() -> None:
    s = histogram_percentiles(parse_histogram(""))
    assert s["count"] == 0 and s["p99"] is None
