"""bench/node.py judges its stream from the numbers: a receive lag that stays bounded is no
backlog (one sample's lag includes the diagnostics message's own transit), a lost query or a lag
that grows from the first half of the run to the second is."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import node as node_bench  # noqa: E402  (bench/node.py)


def _node_bench():
    return node_bench


def _stream(**changes):
    stream = {"sent": 1200, "received_by_node": 1200, "max_receive_lag_msgs": 5,
              "max_receive_lag_msgs_first_half": 5, "max_receive_lag_msgs_second_half": 4,
              "max_pending": 1, "wait_ms_first_half_p50": 70.0, "wait_ms_second_half_p50": 73.0}
    stream.update(changes)
    return stream


def test_a_bounded_lag_with_every_query_received_keeps_up():
    reading = _node_bench().stream_reading(_stream())
    assert "keeps up with the stream" in reading and "NOT" not in reading
    assert "5 messages at most in the first half, 4 in the second" in reading


def test_a_lost_query_or_a_growing_lag_does_not_keep_up():
    bench = _node_bench()
    assert "does NOT keep up: 1190 of 1200" in bench.stream_reading(_stream(received_by_node=1190))
    grows = bench.stream_reading(_stream(max_receive_lag_msgs=30, max_receive_lag_msgs_second_half=30))
    assert "does NOT keep up" in grows and "largest 5 in the first half, 30 in the second" in grows


def test_a_backlog_and_a_growing_wait_are_named():
    reading = _node_bench().stream_reading(_stream(max_pending=4, wait_ms_second_half_p50=400.0))
    assert "Up to 4 queries waited: a backlog." in reading
    assert "grew over the run (70 -> 400 ms median)" in reading
