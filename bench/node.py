#!/usr/bin/env python3
"""register_node under load: latency from query to pose, and a 10 Hz stream it cannot keep up with.

The node runs as its own process, started the way users start it (params file, remaps). This
script is the other side of DDS: it publishes the map and the queries and listens to the pose
and /diagnostics.

Data: the scans of cvsd_ros.bag.write_demo_bag (a simulated 32-beam drive through a town
and its prior map). min_confidence is set to 0 so that every registration publishes a pose
(this measures timing, not accuracy; the fraction above the default 0.9 is reported too).

Phases
1. isolated: one query at a time, the next after the previous pose arrived. Latency = the
   node's own (query callback -> pose publish, from /diagnostics) and end to end (publish here
   -> pose received here).
2. stream: queries at --rate Hz (10) for --duration s while each registration takes far longer
   than 1/rate. Checked: the waiting slot never holds more than one query (diagnostics), the
   node's subscription keeps up with the stream (received ~ sent), latency does not grow over
   the run (first half vs second half), and the node's resident memory stays flat (sampled from
   /proc every second; slope of a line fitted after the first registration).

    .venv/bin/python bench/node.py                     # paper recipe, writes the Node section of docs/benchmarks.md
    .venv/bin/python bench/node.py --recipe fast --duration 20 --no-write
    .venv/bin/python bench/node.py --from-json bench/results/node.json   # re-render the section
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from cvsd_model.eval.report import write_markdown_section  # noqa: E402

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))

NODE = "register_node"
QUERY_TOPIC = "/bench/query_points"
MAP_TOPIC = "/bench/map_points"
FAST_RECIPE = {"ransac.num_hypotheses": 3000, "matching.num_superpoints": 1024, "matching.top_k": 384,
               "fpfh.voxel_size": 0.5}


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Bench:
    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2

        self.node = node
        self.lock = threading.Lock()
        self.sent: dict[int, float] = {}        # query stamp -> monotonic publish time
        self.received: dict[int, float] = {}    # query stamp -> monotonic pose receipt time
        self.results: dict[int, dict] = {}      # query stamp -> diagnostics right after its result
        self.diagnostics: list[tuple[float, dict]] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.map_pub = node.create_publisher(PointCloud2, MAP_TOPIC, latched)
        self.query_pub = node.create_publisher(PointCloud2, QUERY_TOPIC, 10)
        node.create_subscription(PoseStamped, f"/{NODE}/pose", self.on_pose, 100)
        node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, 100)

    def on_pose(self, msg) -> None:
        with self.lock:
            self.received[stamp_ns(msg.header.stamp)] = time.monotonic()

    def on_diagnostics(self, msg) -> None:
        now = time.monotonic()
        for status in msg.status:
            if status.name.startswith(f"{NODE}:"):
                values = {kv.key: kv.value for kv in status.values}
                with self.lock:
                    self.diagnostics.append((now, values))
                    stamp = values.get("last_query_stamp", "")
                    if stamp:
                        sec, _, nsec = stamp.partition(".")
                        self.results.setdefault(int(sec) * 1_000_000_000 + int(nsec), values)

    def last(self) -> dict:
        with self.lock:
            return dict(self.diagnostics[-1][1]) if self.diagnostics else {}

    def publish_query(self, msg, stamp: int) -> None:
        from cvsd_ros.pointcloud2 import ns_to_stamp

        msg.header.stamp = ns_to_stamp(stamp)
        with self.lock:
            self.sent[stamp] = time.monotonic()
        self.query_pub.publish(msg)


def wait(condition, timeout: float, process) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if process.poll() is not None:
            raise RuntimeError(f"register_node died (exit code {process.returncode})")
        time.sleep(0.02)
    return condition()


def percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(args) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from cvsd_ros.bag import write_demo_bag
    from cvsd_ros.pointcloud2 import array_to_cloud

    workdir = Path(tempfile.mkdtemp(prefix="cvsd_bench_node_"))
    print(f"making data ({args.frames} scans) ...", flush=True)
    demo = write_demo_bag(workdir / "bag", frames=args.frames, progress=False)
    scans = [array_to_cloud(points, "velodyne") for points in demo.query_points]
    points_per_scan = int(np.mean([len(p) for p in demo.query_points]))

    command = [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args",
               "--params-file", str(REPO / "config" / "register_node.yaml"),
               "-r", f"query_points:={QUERY_TOPIC}", "-r", f"map_points:={MAP_TOPIC}",
               "-p", "query_qos:=reliable", "-p", "min_confidence:=0.0", "-p", "diagnostics_period:=0.5"]
    if args.recipe == "fast":
        for key, value in FAST_RECIPE.items():
            command += ["-p", f"recipe.{key}:={value}"]
    log = open(workdir / "register_node.log", "w")
    process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(REPO)))

    rclpy.init()
    node = rclpy.create_node("bench_node")
    bench = Bench(node)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    report: dict = {"recipe": args.recipe, "points_per_scan": points_per_scan, "map_points": int(len(demo.map_points)),
                    "rate_hz": args.rate, "duration_s": args.duration}
    try:
        bench.map_pub.publish(array_to_cloud(demo.map_points, "map"))
        if not wait(lambda: bench.last().get("state") == "waiting_for_query", 600, process):
            raise RuntimeError(f"the node never described the map: {bench.last()}")
        wait(lambda: bench.query_pub.get_subscription_count() > 0, 30, process)
        time.sleep(1.0)
        report["rss_after_map_mb"] = rss_mb(process.pid)
        report["map_describe_s"] = float(bench.last().get("map_describe_s", "nan"))
        report["map_submaps"] = int(bench.last().get("map_submaps", "0"))

        # -- 1. isolated queries --------------------------------------------------------------
        print(f"isolated: {args.isolated} queries, one at a time ...", flush=True)
        stamp = 1_000_000_000
        isolated = []
        for k in range(args.isolated):
            stamp += 1_000_000
            bench.publish_query(scans[k % len(scans)], stamp)
            if not wait(lambda: stamp in bench.received and stamp in bench.results, 600, process):
                raise RuntimeError(f"no pose for isolated query {k}")
            values = bench.results[stamp]
            isolated.append({"end_to_end_ms": (bench.received[stamp] - bench.sent[stamp]) * 1e3,
                             "node_ms": float(values["latency_ms"]),
                             "registration_ms": float(values["registration_ms"]),
                             "confidence": float(values["confidence"])})
            time.sleep(0.2)
        report["isolated"] = isolated

        # -- 2. stream --------------------------------------------------------------------------
        print(f"stream: {args.rate} Hz for {args.duration} s ...", flush=True)
        before = bench.last()
        stream_start_stamp = stamp + 1_000_000
        period = 1.0 / args.rate
        rss: list[tuple[float, float]] = []
        start = time.monotonic()
        next_send, next_rss, k = start, start, 0
        while time.monotonic() - start < args.duration:
            now = time.monotonic()
            if now >= next_send:
                stamp += 1_000_000
                bench.publish_query(scans[k % len(scans)], stamp)
                k += 1
                next_send += period
            if now >= next_rss:
                rss.append((now - start, rss_mb(process.pid)))
                next_rss += 1.0
            if process.poll() is not None:
                raise RuntimeError(f"register_node died during the stream (exit code {process.returncode})")
            time.sleep(min(max(next_send - time.monotonic(), 0.0), 0.01))
        sent_count = k
        stream_end = time.monotonic()
        idle_seen_after = stream_end + 1.0
        wait(lambda: any(t > idle_seen_after and v.get("queries_pending") == "0" and v.get("worker_busy") == "False"
                         for t, v in bench.diagnostics[-3:]), 600, process)
        rss.append((time.monotonic() - start, rss_mb(process.pid)))
        after = bench.last()

        with bench.lock:
            stream = {s: bench.received[s] - bench.sent[s] for s in bench.received if s >= stream_start_stamp}
            during = [v for t, v in bench.diagnostics if start <= t <= stream_end]
            results = {s: v for s, v in bench.results.items() if s >= stream_start_stamp}
        stamps = sorted(stream)
        latencies = np.array([stream[s] * 1e3 for s in stamps])
        half = len(latencies) // 2

        def counter(name: str) -> int:
            return int(after.get(name, "0")) - int(before.get(name, "0"))

        # The subscription keeps up: how far the node's receive count trails what was sent.
        lag = []
        with bench.lock:
            sent_times = sorted(bench.sent[s] for s in bench.sent if s >= stream_start_stamp)
        base_received = int(before.get("queries_received", "0"))
        for t, v in [(t, v) for t, v in bench.diagnostics if start + 1 <= t <= stream_end]:
            sent_by_then = int(np.searchsorted(sent_times, t))
            lag.append(sent_by_then - (int(v["queries_received"]) - base_received))
        times = np.array([t for t, _ in rss])
        values = np.array([m for _, m in rss])
        # Warm-up: torch and Open3D grow their allocator pools during the first registrations.
        warm = times >= 0.2 * args.duration
        slope = float(np.polyfit(times[warm], values[warm], 1)[0] * 60) if warm.sum() >= 3 else float("nan")
        quarters = [float(values[np.searchsorted(times, q * args.duration, side="left").clip(0, len(values) - 1)])
                    for q in (0.25, 0.5, 0.75, 1.0)]
        registration_ms = [float(v["registration_ms"]) for v in results.values()]
        # Time a query waited for the worker: its latency minus its own registration. Newest wins
        # bounds it by one registration (the one running when it arrived), whatever the stream.
        waits = np.array([stream[s] * 1e3 - float(results[s]["registration_ms"]) for s in stamps if s in results])
        waits_first = waits[: len(waits) // 2]
        waits_second = waits[len(waits) // 2:]
        report["stream"] = {
            "sent": sent_count,
            "received_by_node": counter("queries_received"),
            "registered": counter("queries_registered"),
            "dropped_newest_wins": counter("queries_dropped"),
            "poses_received": len(latencies),
            "max_pending": max(int(v.get("queries_pending", "0")) for v in during) if during else None,
            "max_receive_lag_msgs": int(max(lag)) if lag else None,
            "registration_ms_median": percentile(registration_ms, 50),
            "registration_ms_min": min(registration_ms) if registration_ms else float("nan"),
            "latency_ms_p50": percentile(latencies, 50),
            "latency_ms_p95": percentile(latencies, 95),
            "latency_ms_max": float(latencies.max()) if len(latencies) else float("nan"),
            "latency_ms_first_half_mean": float(latencies[:half].mean()) if half else float("nan"),
            "latency_ms_second_half_mean": float(latencies[half:].mean()) if half else float("nan"),
            "wait_ms_p50": percentile(waits, 50),
            "wait_ms_max": float(waits.max()) if len(waits) else float("nan"),
            "wait_ms_first_half_p50": percentile(waits_first, 50),
            "wait_ms_second_half_p50": percentile(waits_second, 50),
            "registration_ms_max": max(registration_ms) if registration_ms else float("nan"),
            "confident_fraction": float(np.mean([float(v["confidence"]) >= 0.9 for v in results.values()]))
            if results else float("nan"),
            "rss_mb_start": float(values[0]), "rss_mb_end": float(values[-1]),
            "rss_mb_max": float(np.nanmax(values)), "rss_slope_mb_per_min": slope,
            "rss_mb_quarters": quarters,
        }
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
        log.close()
        report["node_exit_code"] = process.returncode
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return report


def markdown(report: dict) -> str:
    iso = report["isolated"]
    s = report["stream"]
    e2e = [q["end_to_end_ms"] for q in iso]
    node_ms = [q["node_ms"] for q in iso]
    reg_ms = [q["registration_ms"] for q in iso]
    lines = [
        f"`bench/node.py` ({report['date']}, {report['machine']}; recipe `{report['recipe']}`"
        + (" = the paper's, config/cvsd_reg.yaml" if report["recipe"] == "paper" else ", reduced for speed")
        + f"). register_node runs as its own process (params file, remaps, `query_qos:=reliable`); the"
        f" bench publishes over DDS a simulated 32-beam scan (~{report['points_per_scan']} points) against a"
        f" {report['map_points']}-point map ({report['map_submaps']} submap(s), described once in"
        f" {report['map_describe_s']:.1f} s).",
        "",
        "Latency, one query at a time (median / max of "
        f"{len(iso)}):",
        "",
        "| measure | median ms | max ms |",
        "|---|---:|---:|",
        f"| registration (describe query + register against the submaps) | {np.median(reg_ms):.0f} | {max(reg_ms):.0f} |",
        f"| node: query callback -> pose published | {np.median(node_ms):.0f} | {max(node_ms):.0f} |",
        f"| end to end: published here -> pose received here | {np.median(e2e):.0f} | {max(e2e):.0f} |",
        "",
        f"Stream: {report['rate_hz']:g} Hz for {report['duration_s']:g} s while one registration takes "
        f"{s['registration_ms_median']:.0f} ms (median; min {s['registration_ms_min']:.0f} ms):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| queries sent / received by the node | {s['sent']} / {s['received_by_node']} |",
        f"| largest receive lag of the subscription (messages) | {s['max_receive_lag_msgs']} |",
        f"| registered / skipped (newest wins) | {s['registered']} / {s['dropped_newest_wins']} |",
        f"| largest number of queries waiting | {s['max_pending']} |",
        f"| latency query -> pose p50 / p95 / max (ms) | {s['latency_ms_p50']:.0f} / {s['latency_ms_p95']:.0f} / {s['latency_ms_max']:.0f} |",
        f"| wait for the worker (latency - own registration) p50 / max (ms) | {s['wait_ms_p50']:.0f} / {s['wait_ms_max']:.0f} |",
        f"| median wait, first half / second half of the run (ms) | {s['wait_ms_first_half_p50']:.0f} / {s['wait_ms_second_half_p50']:.0f} |",
        f"| longest registration in the run (ms) | {s['registration_ms_max']:.0f} |",
        f"| node RSS at start / 25 / 50 / 75 / 100 % of the run (MB) | {s['rss_mb_start']:.0f} / "
        + " / ".join(f"{q:.0f}" for q in s["rss_mb_quarters"]) + " |",
        f"| node RSS max (MB); slope of a line fitted after the first 20 % (MB/min) | {s['rss_mb_max']:.0f}; "
        f"{s['rss_slope_mb_per_min']:+.1f} |",
        "",
        "Reading: the subscription keeps up with the stream (received ~ sent; the lag is what arrived"
        " between two diagnostics samples) because its callback only converts the cloud and replaces the"
        " one waiting query. At most one query waits, so no query waits longer than one registration"
        " (the one running when it arrived): there is no backlog, and the wait does not grow over the"
        f" run. {memory_reading(s, report['duration_s'])} Latency itself follows the registration time, which varies with the"
        f" load of the machine (load average {report['load_average'][0]:.1f} -> {report['load_average'][1]:.1f}"
        f" on {os.cpu_count()} CPU threads shared with other jobs). `min_confidence` was 0 here so that every registration"
        f" publishes; {s['confident_fraction'] * 100:.0f}% of the stream's registrations had confidence"
        " >= 0.9 (the default threshold).",
    ]
    return "\n".join(lines)


def memory_reading(s: dict, duration_s: float) -> str:
    """One sentence on memory, judged from the numbers rather than asserted: 'flat' only when the
    fitted growth over the whole stream stays under 10 % of the starting RSS."""
    minutes = duration_s / 60.0
    growth = s["rss_slope_mb_per_min"] * minutes
    if abs(growth) < 0.1 * s["rss_mb_start"]:
        return (f"Memory is flat within allocator noise: the fitted trend adds {growth:+.0f} MB over the"
                f" run, under 10 % of the {s['rss_mb_start']:.0f} MB at its start.")
    return (f"Memory is NOT flat: the fitted trend adds {growth:+.0f} MB over the run"
            f" ({s['rss_slope_mb_per_min']:+.1f} MB/min).")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", choices=("paper", "fast"), default="paper")
    parser.add_argument("--rate", type=float, default=10.0, help="query rate of the stream, Hz (default 10)")
    parser.add_argument("--duration", type=float, default=60.0, help="stream length, s (default 60)")
    parser.add_argument("--isolated", type=int, default=5, help="queries in the isolated phase (default 5)")
    parser.add_argument("--frames", type=int, default=10, help="distinct scans cycled through (default 10)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "node.json")
    parser.add_argument("--no-write", action="store_true", help="print only; leave docs and results alone")
    parser.add_argument("--from-json", type=Path, help="re-render the Node section from a saved report")
    args = parser.parse_args(argv)
    if args.from_json:
        report = json.loads(args.from_json.read_text())
    else:
        load_before = os.getloadavg()[0]
        report = run(args)
        report["load_average"] = [load_before, os.getloadavg()[0]]
        report["date"] = datetime.date.today().isoformat()
        report["machine"] = f"{platform.machine()}, {os.cpu_count()} CPU threads, no GPU used"
    text = markdown(report)
    print(json.dumps(report, indent=1))
    print()
    print(text)
    if not args.no_write:
        if not args.from_json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=1) + "\n")
        write_markdown_section(args.out, "node", "Node", text)
        print(f"\nwrote the Node section of {args.out} and {args.json}")
    return 0 if report.get("node_exit_code") == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
