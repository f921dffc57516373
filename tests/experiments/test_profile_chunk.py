"""experiments/profile_chunk.py's trace summary on a hand-written Perfetto trace."""

import gzip
import json
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)

from experiments.profile_chunk import summarise  # noqa: E402


def test_summary_sums_durations_per_op_and_process(tmp_path):
    events = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
        # two iterations: fusion 30 + 50 us, gemm 20 us twice, one 5 us device-to-host copy per iteration
        {"ph": "X", "pid": 1, "tid": 7, "name": "loop_fusion", "dur": 30.0},
        {"ph": "X", "pid": 1, "tid": 7, "name": "loop_fusion", "dur": 50.0},
        {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "dur": 20.0},
        {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "dur": 20.0},
        {"ph": "X", "pid": 1, "tid": 8, "name": "MemcpyDtoH", "dur": 5.0},
        {"ph": "X", "pid": 1, "tid": 8, "name": "MemcpyDtoH", "dur": 5.0},
        {"ph": "X", "pid": 2, "tid": 3, "name": "python", "dur": 1000.0},
        {"ph": "i", "pid": 1, "tid": 7, "name": "marker"},
    ]
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    lines = summarise(str(path), n_iters=2, top=5)
    text = "\n".join(lines)
    # device first: 130 us over 2 iterations = 0.065 ms, 6 events / 2 = 3.0 per iteration
    assert lines[0].startswith("## /device:GPU:0: busy 0.065 ms per iteration") and "3.0 events" in lines[0]
    assert "| loop_fusion | 0.0400 | 61.5% | 1.0 |" in text
    assert "| gemm | 0.0200 | 30.8% | 1.0 |" in text
    assert "device-to-host copies: 1.0 per iteration" in text
    assert "## /host:CPU: busy 0.500 ms per iteration" in text
