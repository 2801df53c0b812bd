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

    .venv/bin/python bench/node.py                     # the node's defaults, writes the Node section of docs/benchmarks.md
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

from cvsd_model.eval.report import CPU_FLAGS_CHECKED, code_dirty, write_markdown_section  # noqa: E402
from cvsd_model.eval.report import cpu_flags as report_cpu_flags  # noqa: E402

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
               "-p", "query_qos:=reliable", "-p", "min_confidence:=0.0", "-p", "diagnostics_period:=0.5",
               # The bench's scans carry synthetic stamps (1 s + k ms) and no TF, as the demo bag's:
               # never aged, the sensor is the base.
               "-p", "max_scan_age:=0.0", "-p", "extrinsic_source:=static"]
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
        lag_times = []
        for t, v in [(t, v) for t, v in bench.diagnostics if start + 1 <= t <= stream_end]:
            sent_by_then = int(np.searchsorted(sent_times, t))
            lag.append(sent_by_then - (int(v["queries_received"]) - base_received))
            lag_times.append(t)
        # The lag of one sample includes the diagnostics message's own transit, so a few messages
        # are no backlog; a backlog shows as a lag that grows from the first half to the second.
        middle = start + 1 + 0.5 * (stream_end - start - 1)
        lag_first = [g for g, t in zip(lag, lag_times) if t < middle]
        lag_second = [g for g, t in zip(lag, lag_times) if t >= middle]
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
            "max_receive_lag_msgs_first_half": int(max(lag_first)) if lag_first else None,
            "max_receive_lag_msgs_second_half": int(max(lag_second)) if lag_second else None,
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
        f"Command: `{report.get('command', 'bench/node.py')}` at commit {report.get('commit', '?')}"
        + (" (with uncommitted changes)" if report.get("dirty") else "")
        + f", {report['date']}; {report['machine']}, {report.get('cpu_flags', 'CPU flags unknown')} (checked:"
        f" {CPU_FLAGS_CHECKED}), load average"
        f" {report['load_average'][0]:.1f} -> {report['load_average'][1]:.1f}. Recipe: "
        + ("the node's defaults (config/register_node.yaml: product recipe config/relocalization.yaml with its"
           " pose verification, BEV place search; FPFH descriptors through this project's pose pipeline, not"
           " CVSD-Reg)" if report["recipe"] == "default" else "the tests' reduced recipe (FAST_RECIPE)")
        + ". register_node runs as its own process (params file, remaps, `query_qos:=reliable`); the"
        f" bench publishes over DDS a simulated 32-beam scan (~{report['points_per_scan']} points) against a"
        f" {report['map_points']}-point map ({report['map_submaps']} submap(s), described once in"
        f" {report['map_describe_s']:.1f} s).",
        "",
        "Latency, one query at a time (median / max of "
        f"{len(iso)}):",
        "",
        "| measure | median ms | max ms |",
        "|---|---:|---:|",
        f"| registration (the relocalizer's whole search for the query) | {np.median(reg_ms):.0f} | {max(reg_ms):.0f} |",
        f"| node: query callback -> pose published | {np.median(node_ms):.0f} | {max(node_ms):.0f} |",
        f"| end to end: published here -> pose received here | {np.median(e2e):.0f} | {max(e2e):.0f} |",
        "",
        f"Stream: {report['rate_hz']:g} Hz for {report['duration_s']:g} s while one registration takes "
        f"{s['registration_ms_median']:.0f} ms (median; min {s['registration_ms_min']:.0f} ms):",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| queries sent / received by the node | {s['sent']} / {s['received_by_node']} |",
        f"| largest receive lag of the subscription (messages): first half / second half |"
        f" {s.get('max_receive_lag_msgs_first_half', '-')} / {s.get('max_receive_lag_msgs_second_half', '-')} |",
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
        "Reading: " + stream_reading(s) + f" {memory_reading(s, report['duration_s'])} Latency follows the"
        f" registration time, which varies with the load of the machine (load average"
        f" {report['load_average'][0]:.1f} -> {report['load_average'][1]:.1f} on {os.cpu_count()} CPU threads shared"
        " with other jobs). `min_confidence` was 0 here so that every registration publishes;"
        f" {s['confident_fraction'] * 100:.0f}% of the stream's registrations had confidence >= 0.9 (the default"
        " threshold).",
    ]
    return "\n".join(lines)


def stream_reading(s: dict) -> str:
    """What the stream's numbers say, judged from them: keeping up (every query received, and the
    receive lag not growing from the first half of the run to the second: one sample's lag includes
    the diagnostics message's own transit), at most one query waiting, and the wait for the worker
    not growing either."""
    lag_first, lag_second = s.get("max_receive_lag_msgs_first_half"), s.get("max_receive_lag_msgs_second_half")
    lag_grows = lag_first is not None and lag_second is not None and lag_second > lag_first + 3
    keeps_up = s["received_by_node"] >= s["sent"] and not lag_grows
    one_waits = s["max_pending"] is not None and s["max_pending"] <= 1
    grows = s["wait_ms_second_half_p50"] > 1.2 * s["wait_ms_first_half_p50"] + 50.0
    return " ".join([
        (f"The subscription keeps up with the stream: every query received, and the receive lag (which"
         f" includes the diagnostics message's own transit) did not grow ({lag_first} messages at most in the"
         f" first half, {lag_second} in the second)." if keeps_up else
         f"The subscription does NOT keep up: {s['received_by_node']} of {s['sent']} received, lag up to"
         f" {s['max_receive_lag_msgs']} messages (largest {lag_first} in the first half, {lag_second} in the"
         " second)."),
        ("At most one query waited, so none waited longer than the registration running when it arrived."
         if one_waits else f"Up to {s['max_pending']} queries waited: a backlog."),
        (f"The wait for the worker grew over the run ({s['wait_ms_first_half_p50']:.0f} -> "
         f"{s['wait_ms_second_half_p50']:.0f} ms median)." if grows else
         f"The wait for the worker did not grow ({s['wait_ms_first_half_p50']:.0f} ms median in the first half,"
         f" {s['wait_ms_second_half_p50']:.0f} ms in the second)."),
    ])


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


# ---------------------------------------------------------------------------------------------
# Large maps (issue 12, item 7): a simulated 1 km x 1 km town, hundreds of submaps
# ---------------------------------------------------------------------------------------------
# The node's submap layout (config/register_node.yaml) at a 0.5 m map voxel (the node's default is
# 0.2 m), and the reduced recipe the relocalizer tests use (FAST_RECIPE: 0.5 m FPFH voxel, 1024
# superpoints, 3000 hypotheses), so that describing the map once fits on two shared cores.
LARGE_MAP_SETTINGS = {"voxel_size": 0.5, "submap_size": 100.0, "submap_overlap": 60.0, "min_submap_points": 500}
LARGE_RECIPE = dict(FAST_RECIPE)
LARGE_DATA_VERSION = 3


def crop_query(map_points: np.ndarray, T_map_sensor: np.ndarray, radius: float, rng) -> np.ndarray:
    """The labelled crop variant (`--query-kind crop`), not a relocalization query: map points
    within `radius` (XY) of the sensor, in the sensor frame, with 2 cm noise (the rule of
    test_relocalizer's crops). It fits its map by construction."""
    near = map_points[np.linalg.norm(map_points[:, :2] - T_map_sensor[:2, 3], axis=1) < radius]
    local = (near[:, :3].astype(np.float64) - T_map_sensor[:3, 3]) @ T_map_sensor[:3, :3]
    local += rng.normal(0.0, 0.02, local.shape)
    return np.c_[local, near[:, 3]].astype(np.float32)


def make_query(kind: str, scene, sensor: str, map_points, T, seed: int, radius: float) -> np.ndarray:
    """A live scan of `sensor` (cvsd_model.datasets.pair_sources.make_sim_sensor) ray-cast at T
    (the default), or the crop variant."""
    from cvsd_model.datasets.pair_sources import make_sim_sensor
    from cvsd_model.sim import simulate_scan

    if kind == "crop":
        return crop_query(map_points, T, radius, np.random.default_rng(seed))
    return simulate_scan(scene, make_sim_sensor(sensor), T, seed=seed)


def large_map_data(args) -> dict:
    """The town, its map and the queries; cached as .npz under --cache-dir/bench (seeded, so the
    same arguments give the same arrays)."""
    import math

    from tqdm import tqdm

    from cvsd_model.sim import SpinningLidar, make_map, make_urban_scene
    from cvsd_model.sim.scenarios import street_drive, unvisited_poses

    sensors = args.query_sensors.split(",")
    name = (f"town{args.town_seed}_{args.size_m:g}m_q{args.queries}x{args.query_kind}-{'-'.join(sensors)}"
            f"_t{args.tracks}x{args.track_steps}_v{LARGE_DATA_VERSION}.npz")
    path = args.cache_dir / "bench" / name
    if path.is_file():
        data = dict(np.load(path))
        data["cached_path"] = str(path)
        return data
    t0 = time.perf_counter()
    print(f"building the {args.size_m:g} m town (seed {args.town_seed}) ...", flush=True)
    scene = make_urban_scene(seed=args.town_seed, size_m=args.size_m)
    drive = street_drive(scene, spacing_m=20.0)
    map_lidar = SpinningLidar(beams=32, horizontal_resolution_deg=0.4, max_range=50.0)
    clouds = []
    for start in tqdm(range(0, len(drive), 100), desc="map scans (x100)", unit="batch"):
        clouds.append(make_map(scene, drive[start:start + 100], map_lidar, voxel_size=0.5, seed=start))
    from cvsd_model.sim.scenes import voxel_downsample_with_intensity

    map_points = voxel_downsample_with_intensity(np.concatenate(clouds), 0.5)
    # Global queries: live scans of sensors unlike the 32-beam mapper (cycled), at street poses
    # the drive never visited, at any heading.
    poses = unvisited_poses(scene, drive, args.queries, seed=args.town_seed + 1)
    queries = [make_query(args.query_kind, scene, sensors[k % len(sensors)], map_points, T, 10_000 + k, 30.0)
               for k, T in enumerate(poses)]
    # Tracks: a start pose, then steps of 3 m along the heading; odometry drifts 1 % in distance
    # and 0.2 deg of yaw per step (seeded).
    rng = np.random.default_rng(args.town_seed + 2)
    starts = scene.random_sensor_poses(args.tracks, seed=args.town_seed + 3)
    track_true, track_odom, track_points = [], [], []
    for j, T0 in enumerate(starts):
        T_odom = np.eye(4)
        for k in range(args.track_steps):
            T = T0 @ np.linalg.matrix_power(_step(3.0, 0.0), k)
            if k:
                yaw = math.radians(rng.normal(0.0, 0.2))
                T_odom = T_odom @ _step(3.0 * (1 + rng.normal(0.0, 0.01)), yaw)
            track_true.append(T)
            track_odom.append(T_odom.copy())
            track_points.append(make_query(args.query_kind, scene, sensors[j % len(sensors)], map_points, T,
                                           20_000 + 100 * j + k, 30.0))
    data = {"map_points": map_points, "drive": drive, "query_poses": poses,
            "query_sizes": np.array([len(q) for q in queries]), "query_points": np.concatenate(queries),
            "track_true": np.array(track_true), "track_odom": np.array(track_odom),
            "track_sizes": np.array([len(q) for q in track_points]),
            "track_points": np.concatenate(track_points), "seconds": np.array(time.perf_counter() - t0)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **data)
    os.replace(tmp, path)
    data["cached_path"] = ""
    return data


def _step(distance: float, yaw: float) -> np.ndarray:
    import math

    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[0, 3] = distance
    return T


def _split(points: np.ndarray, sizes: np.ndarray) -> list[np.ndarray]:
    return np.split(points, np.cumsum(sizes)[:-1])


def _errors(T_est, T_true) -> tuple[float, float]:
    from cvsd_model.eval.metrics import registration_errors

    return registration_errors(T_est, T_true)


def _progress_registrator():
    from cvsd_model.registration import Registrator

    class ProgressRegistrator(Registrator):
        """The Registrator, ticking a progress bar per describe while a map is prepared."""

        progress = None

        def describe(self, points, **kwargs):
            out = super().describe(points, **kwargs)
            if self.progress is not None:
                self.progress.update(1)
            return out

    return ProgressRegistrator


def _ProgressRegistrator(**overrides):
    return _progress_registrator()(**overrides)


def _best_of(candidates, threshold: float):
    """The relocalizer's choice among registered candidates (global search: all agree)."""
    return max(candidates, key=lambda c: (c.confidence >= threshold and c.agrees, c.confidence, c.num_inliers))


def large_map_run(args) -> dict:
    import torch
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    from cvsd_ros.map_cache import MapCache
    from dataclasses import replace

    from cvsd_ros.map_search import METHODS, ScreeningConfig, ScreeningIndex, score_submaps
    from cvsd_ros.relocalizer import MapSettings, QueryJob, Relocalizer, map_fingerprint
    from cvsd_ros.tracking import SearchSettings

    data = large_map_data(args)
    map_points = data["map_points"]
    settings = MapSettings(**LARGE_MAP_SETTINGS)
    registrator = _ProgressRegistrator(**LARGE_RECIPE)
    cache = MapCache(args.cache_dir / "maps", log=lambda m: print(m, flush=True))
    reloc = Relocalizer(registrator, settings, min_confidence=args.min_confidence, screen_keep=args.keep,
                        search=SearchSettings(), map_cache=cache)
    report: dict = {"settings": LARGE_MAP_SETTINGS, "recipe": LARGE_RECIPE, "keep": args.keep,
                    "min_confidence": args.min_confidence, "query_kind": args.query_kind, "threads": args.threads,
                    "size_m": args.size_m, "town_seed": args.town_seed, "map_points": int(len(map_points)),
                    "data_seconds": float(data["seconds"]), "data_cached": bool(data["cached_path"])}
    print(f"map: {len(map_points)} points; preparing (cache {args.cache_dir / 'maps'}) ...", flush=True)
    t0 = time.perf_counter()
    registrator.progress = tqdm(desc="describe submaps", unit="submap")
    prepared = reloc.load_map(map_points, "large-map")
    registrator.progress.close()
    registrator.progress = None
    report["prepare_seconds"] = time.perf_counter() - t0
    report["cache_hit"] = bool(reloc.stats().map_cache_hits)
    report["cache_reason"] = cache.last_reason
    report["describe_seconds"] = prepared.describe_seconds   # of the run that described it
    report["submaps"] = len(prepared.submaps)
    report["map_points_after_voxel"] = prepared.num_points
    key = None
    from cvsd_ros.map_cache import cache_key

    key = cache_key(map_fingerprint(map_points, settings), registrator)
    entry = cache.path(key)
    report["cache_entry_mb"] = sum(f.stat().st_size for f in entry.iterdir()) / 1e6 if entry.is_dir() else None
    t0 = time.perf_counter()
    again = cache.load(key)
    report["cache_load_seconds"] = time.perf_counter() - t0 if again is not None else None
    del again
    if args.prepare_only:
        return report

    screening = ScreeningConfig()
    index = ScreeningIndex(prepared.submaps)
    queries = _split(data["query_points"], data["query_sizes"])
    poses = data["query_poses"]
    rows = []
    for k, (points, T_true) in enumerate(tqdm(list(zip(queries, poses)), desc="global", unit="query")):
        reloc.set_hint(None)
        reloc.screen_keep = args.keep
        loc = reloc.localize(QueryJob(points=points))
        rte, rre = _errors(loc.T_map_base, T_true)
        row = {"query": k, "points": int(len(points)), "seconds": loc.registration_seconds,
               "rte_m": rte, "rre_deg": rre, "success": bool(rte <= 1.0 and rre <= 2.0),
               "confidence": loc.confidence, "accepted": loc.accepted, "submap": loc.submap_index,
               "searched": loc.submaps_searched, "screened": loc.submaps_screened}
        # Not timed: the full screening order, and where the submaps holding the true position
        # rank in it (the query is described again: describe is deterministic).
        desc = registrator.describe(points)
        x, y = T_true[0, 3], T_true[1, 3]
        holding = [s.index for s in prepared.submaps if s.distance_xy(x, y) == 0.0]
        row["true_submaps"] = len(holding)
        row["true_rank_by_method"] = {}
        for method in METHODS:   # the default's order is the one the relocalizer used
            config = replace(screening, method=method)
            t1 = time.perf_counter()
            scores = score_submaps(desc, index, config=config)
            seconds = time.perf_counter() - t1
            method_order = sorted(range(len(prepared.submaps)), key=lambda i: (-float(scores[i]), i))
            ranks = {prepared.submaps[i].index: r for r, i in enumerate(method_order)}
            row["true_rank_by_method"][method] = min(ranks[i] for i in holding) + 1 if holding else None
            if method == screening.method:
                row["screen_all_seconds"] = seconds
                order, rank_of = method_order, ranks
        row["true_rank"] = row["true_rank_by_method"][screening.method]
        if k < args.exhaustive:
            reloc.set_hint(None)
            reloc.screen_keep = 0
            full = reloc.localize(QueryJob(points=points))
            erte, erre = _errors(full.T_map_base, T_true)
            row.update({"exhaustive_seconds": full.registration_seconds, "exhaustive_rte_m": erte,
                        "exhaustive_rre_deg": erre, "exhaustive_success": bool(erte <= 1.0 and erre <= 2.0),
                        "exhaustive_submap": full.submap_index, "exhaustive_searched": full.submaps_searched,
                        "exhaustive_winner_rank": rank_of[full.submap_index] + 1})
            by_index = {c.submap_index: c for c in full.candidates}
            curve = {}
            for keep in (1, 2, 3, 5, 10, 20):
                chosen = [by_index[prepared.submaps[i].index] for i in order[:keep]
                          if prepared.submaps[i].index in by_index]
                if chosen:
                    best = _best_of(chosen, args.min_confidence)
                    r1, r2 = _errors(best.T_map_base, T_true)
                    curve[str(keep)] = bool(r1 <= 1.0 and r2 <= 2.0)
                else:
                    curve[str(keep)] = False
            row["success_at_keep"] = curve
        rows.append(row)
    report["global"] = rows

    # -- tracking with odometry -----------------------------------------------------------------
    reloc.screen_keep = args.keep
    track_points = _split(data["track_points"], data["track_sizes"])
    tracks = []
    steps = args.track_steps
    for j in tqdm(range(args.tracks), desc="tracks", unit="track"):
        reloc.set_hint(None)
        for k in range(steps):
            i = j * steps + k
            loc = reloc.localize(QueryJob(points=track_points[i], T_odom_base=data["track_odom"][i]))
            rte, rre = _errors(loc.T_map_base, data["track_true"][i])
            tracks.append({"track": j, "step": k, "search": loc.search.reason, "seconds": loc.registration_seconds,
                           "screened": loc.submaps_screened, "searched": loc.submaps_searched,
                           "rte_m": rte, "rre_deg": rre, "success": bool(rte <= 1.0 and rre <= 2.0),
                           "accepted": loc.accepted, "verdict": loc.verdict})
    report["tracking"] = tracks
    return report


def screening_scaling(args) -> dict:
    """Screening time at the submap count of a bigger town: the town's map is split with the same
    settings (its submaps counted, not described), and every submap gets random unit descriptors
    of the recipe's shape (superpoints x FPFH bins), so the timing is the screen's arithmetic at
    that size; its ranking means nothing here."""
    import torch

    torch.set_num_threads(args.threads)
    from cvsd_model.descriptors.base import Descriptors
    from cvsd_ros.map_search import ScreeningConfig, ScreeningIndex, score_submaps
    from cvsd_ros.relocalizer import MapSettings, split_into_submaps

    # Any cached data of that town will do: the map does not depend on the queries (data versions 1
    # and 2 differ only in the crop rule of the queries).
    found = sorted((args.cache_dir / "bench").glob(f"town{args.town_seed}_{args.scaling_size_m:g}m_*_v*.npz"))
    if found:
        data = {"map_points": np.load(found[0])["map_points"]}
    else:
        data = large_map_data(argparse.Namespace(**{**vars(args), "size_m": args.scaling_size_m}))
    settings = MapSettings(**LARGE_MAP_SETTINGS)
    t0 = time.perf_counter()
    submaps = split_into_submaps(settings_voxel(data["map_points"], settings), settings)
    split_seconds = time.perf_counter() - t0
    g = torch.Generator().manual_seed(0)
    m, dim = int(LARGE_RECIPE["matching.num_superpoints"]), 33
    for s in submaps:
        s.descriptors = Descriptors(torch.rand(m, 3, generator=g) * 100,
                                    torch.nn.functional.normalize(torch.rand(m, dim, generator=g), dim=1), m)
    t0 = time.perf_counter()
    index = ScreeningIndex(submaps)
    index_seconds = time.perf_counter() - t0
    query = Descriptors(torch.rand(m, 3, generator=g) * 60, torch.nn.functional.normalize(torch.rand(m, dim, generator=g), dim=1), m)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        score_submaps(query, index, config=ScreeningConfig())
        times.append(time.perf_counter() - t0)
    return {"size_m": args.scaling_size_m, "submaps": len(submaps), "split_seconds": split_seconds,
            "index_seconds": index_seconds, "screen_seconds": times, "map_points": int(len(data["map_points"]))}


def tile_probe(args) -> dict:
    """Why registration fails on this map: each global query against one tile centred on its true
    position (no search involved), for tile edges of 100 m (the node's submap_size) and 60 m (the
    query's 30 m radius x 2), at the bench recipe and with 2048 superpoints."""
    import torch

    torch.set_num_threads(args.threads)
    from cvsd_model.registration import Registrator

    data = large_map_data(args)
    m = data["map_points"]
    queries = _split(data["query_points"], data["query_sizes"])[: args.probe_queries]
    out = {"queries": len(queries), "rows": []}
    for label, over in (("bench recipe", {}), ("bench recipe, 2048 superpoints", {"matching.num_superpoints": 2048})):
        reg = Registrator(**{**LARGE_RECIPE, **over})
        for edge in (100.0, 60.0):
            ok = 0
            for k, points in enumerate(queries):
                T = data["query_poses"][k]
                x, y = T[0, 3], T[1, 3]
                tile = m[(np.abs(m[:, 0] - x) < edge / 2) & (np.abs(m[:, 1] - y) < edge / 2)].copy()
                tile[:, :2] -= np.array([x, y], dtype=np.float32)
                T_local = T.copy()
                T_local[:2, 3] -= (x, y)
                result = reg.register(reg.describe(points), reg.describe(tile))
                rte, rre = _errors(result.transform, T_local)
                ok += int(rte <= 1.0 and rre <= 2.0)
            out["rows"].append({"recipe": label, "tile_m": edge, "success": ok})
            print(out["rows"][-1], flush=True)
    return out


def settings_voxel(points, settings):
    from cvsd_ros.relocalizer import voxel_downsample

    return voxel_downsample(points, settings.voxel_size)


def large_map_markdown(report: dict) -> str:
    g = report.get("global", [])
    t = [r for r in report.get("tracking", []) if r["search"] == "tracking"]
    ex = [r for r in g if "exhaustive_success" in r]
    sec = [r["seconds"] for r in g]
    lines = [
        f"`bench/node.py --large-map` ({report['date']}, {report['machine']}; {report['cpu_flags']}). Relocalizer"
        " level (cvsd_ros.relocalizer.Relocalizer with cvsd_ros.map_search screening and cvsd_ros.map_cache), the"
        " code register_node runs; FPFH descriptors through this project's pose pipeline, not CVSD-Reg."
        f" torch and Open3D on {report['threads']} thread(s), the machine's 2 cores shared with other jobs"
        f" (load average {report['load_average'][0]:.1f} -> {report['load_average'][1]:.1f}), so times are upper"
        " bounds of an idle machine and compare only within this run.",
        "",
        f"Map: a simulated {report['size_m']:g} m x {report['size_m']:g} m town (cvsd_model.sim, seed"
        f" {report['town_seed']}), mapped by 32-beam scans every 20 m along every street (50 m range), voxelised to"
        f" 0.5 m: {report['map_points']:,} points; submaps of the node's layout ({report['settings']['submap_size']:g} m,"
        f" overlap {report['settings']['submap_overlap']:g} m) at a {report['settings']['voxel_size']:g} m map voxel"
        f" (the node's default is 0.2 m): **{report['submaps']} submaps**. Recipe: the paper's pipeline with"
        f" `{json.dumps(report['recipe'])}` (test_relocalizer's reduced recipe; the paper's would describe each"
        " submap several times slower).",
        "",
        "| map preparation | value |",
        "|---|---:|",
        f"| describe every submap (first run, cache miss) | {report['describe_seconds']:.0f} s |",
        f"| read the prepared map from the cache (safetensors + JSON, {report['cache_entry_mb']:.0f} MB) |"
        f" {report['cache_load_seconds']:.1f} s |",
        f"| this run found it in the cache | {'yes' if report['cache_hit'] else 'no (' + report['cache_reason'] + ')'} |",
        "",
    ]
    if g:
        ranks = [r["true_rank"] for r in g if r["true_rank"] is not None]
        lines += [
            f"Queries: {len(g)} seeded random street poses, each a {report['query_kind']} query"
            + (" (map points within 30 m of the sensor, in the sensor frame, 2 cm noise: the rule of"
               " test_relocalizer's crops)" if report["query_kind"] == "crop" else "")
            + f"; success = 1 m / 2 deg; screen_keep = {report['keep']}.",
            "",
            "| global relocalization, no prior | value |",
            "|---|---:|",
            f"| success, screened (keep {report['keep']}) | {sum(r['success'] for r in g)} / {len(g)} |",
            f"| time per query, screened: median / max (describe + screen all + register {report['keep']}) |"
            f" {np.median(sec):.2f} / {max(sec):.2f} s |",
            f"| screening alone (all {report['submaps']} submaps): median | {np.median([r['screen_all_seconds'] for r in g]):.2f} s |",
            f"| rank of the best submap holding the true position: median / worst (of {report['submaps']}) |"
            f" {np.median(ranks):.0f} / {max(ranks)} |",
            f"| true position's submap ranked first | {sum(r == 1 for r in ranks)} / {len(ranks)} |",
        ]
        if "true_rank_by_method" in g[0]:
            for method in g[0]["true_rank_by_method"]:
                mr = [r["true_rank_by_method"][method] for r in g if r["true_rank_by_method"][method] is not None]
                lines.append(f"| rank of the true submap with screening method `{method}`: median / worst / first |"
                             f" {np.median(mr):.0f} / {max(mr)} / {sum(r == 1 for r in mr)} of {len(mr)} |")
        if ex:
            lines += [
                f"| exhaustive (register against all {report['submaps']}), first {len(ex)} queries: success |"
                f" {sum(r['exhaustive_success'] for r in ex)} / {len(ex)} |",
                f"| screened, the same {len(ex)} queries: success | {sum(r['success'] for r in ex)} / {len(ex)} |",
                f"| exhaustive time per query: median | {np.median([r['exhaustive_seconds'] for r in ex]):.0f} s |",
                f"| rank (in the screening order) of the submap the exhaustive search chose: median / worst |"
                f" {np.median([r['exhaustive_winner_rank'] for r in ex]):.0f} /"
                f" {max(r['exhaustive_winner_rank'] for r in ex)} |",
                "| success when registering only the screen's best K (from the exhaustive run's per-submap results),"
                " K = " + ", ".join(ex[0]["success_at_keep"]) + " | "
                + ", ".join(str(sum(r["success_at_keep"][k] for r in ex)) for k in ex[0]["success_at_keep"])
                + f" of {len(ex)} |",
            ]
    if t:
        ts = [r["seconds"] for r in t]
        lines += [
            "",
            f"Tracking with odometry: {report['tracks']} tracks of {report['track_steps']} queries 3 m apart (odometry"
            " with 1 % distance and 0.2 deg/step yaw drift); the first query of each track is global, the others"
            " are searched within the node's tracking_radius (30 m) of the pose odometry predicts from the last"
            " fix, screened to screen_keep when more submaps lie there.",
            "",
            "| tracking | value |",
            "|---|---:|",
            f"| tracked queries: success / accepted | {sum(r['success'] for r in t)} / {sum(r['accepted'] for r in t)}"
            f" of {len(t)} |",
            f"| submaps in the search region: median (screened to {report['keep']}) |"
            f" {np.median([r['screened'] for r in t]):.0f} |",
            f"| time per tracked query: median / max | {np.median(ts):.2f} / {max(ts):.2f} s |",
        ]
    lines += ["", large_map_reading(report)]
    sc = report.get("scaling")
    if sc:
        lines += [
            "",
            f"Screening at the size of a {sc['size_m']:g} m x {sc['size_m']:g} m town (same generator, settings and"
            f" recipe; {sc['map_points']:,} map points): **{sc['submaps']} submaps**. Describing them was not"
            f" affordable in this session (at this run's {report['describe_seconds'] / report['submaps']:.1f} s per"
            f" submap, about {sc['submaps'] * report['describe_seconds'] / report['submaps'] / 60:.0f} min), so this"
            " measures only the screen's arithmetic, on random descriptors of the recipe's shape: median"
            f" {np.median(sc['screen_seconds']):.2f} s to score all {sc['submaps']} (stacking the index once per map:"
            f" {sc['index_seconds']:.1f} s). Registration work does not grow with the map: screen_keep submaps.",
        ]
    probe = report.get("tile_probe")
    if probe:
        lines += ["", f"Why registration fails here (`--tile-probe`, code: {probe.get('code', '?')}): the first"
                  f" {probe['queries']} global queries, each registered against ONE tile centred on its true position"
                  " (no search):", "",
                  "| recipe | tile edge | success |", "|---|---:|---:|"]
        lines += [f"| {r['recipe']} | {r['tile_m']:g} m | {r['success']} / {probe['queries']} |" for r in probe["rows"]]
        lines += ["", "A 30 m-radius query against a 100 m tile (the node's submap_size) mostly fails even at the right"
                  " place, and more superpoints do not fix it; against a tile about the query's own size it mostly"
                  " succeeds. With FPFH, submaps much larger than the query's footprint are the first limit on this"
                  " map, before any screening."]
    lines += ["", f"Code: commit {report.get('commit', '?')} with this bench and cvsd_ros/map_search.py as committed"
              " after it.", "", "    " + report.get("command", ".venv/bin/python bench/node.py --large-map")]
    if sc:
        lines += ["    " + sc.get("command", "")]
    if probe:
        lines += ["    " + probe.get("command", "")]
    return "\n".join(lines)


def large_map_reading(report: dict) -> str:
    """The verdict on the issue's targets, from this report's numbers."""
    g = report.get("global", [])
    ex = [r for r in g if "exhaustive_success" in r]
    t = [r for r in report.get("tracking", []) if r["search"] == "tracking"]
    if not g:
        return ""
    median = float(np.median([r["seconds"] for r in g]))
    parts = [f"Against the targets of issue 12: global relocalization took {median:.2f} s per query (median;"
             f" {'under' if median < 3 else 'over'} 3 s)"]
    if ex:
        s_screen = sum(r["success"] for r in ex)
        s_full = sum(r["exhaustive_success"] for r in ex)
        verdict = ("screening kept the success rate of registering against every submap" if s_screen >= s_full else
                   "screening did NOT keep the success rate of registering against every submap")
        parts.append(f"{verdict} ({s_screen} vs {s_full} of {len(ex)} queries; {sum(r['success'] for r in g)} of"
                     f" {len(g)} screened in all): the submap the exhaustive search chose ranked"
                     f" {np.median([r['exhaustive_winner_rank'] for r in ex]):.0f}th (median) in the screening order,"
                     " so a small screen_keep misses it, and the submaps holding the true position rank"
                     f" {np.median([r['true_rank'] for r in g if r['true_rank']]):.0f}th (median). With FPFH against"
                     " this aggregated map the descriptor agreement the screen measures does not single out the"
                     " right place (neither score does; see the per-method rows)")
    if t:
        tm = float(np.median([r["seconds"] for r in t]))
        parts.append(f"tracking with odometry took {tm:.2f} s per query (median; {'under' if tm < 1 else 'over'}"
                     " 1 s): describing the query and registering screen_keep submaps, under the load of a shared"
                     " machine")
    return "; ".join(parts) + "."


def cpu_flags() -> str:
    wanted = report_cpu_flags()
    return "CPU flags: " + (", ".join(wanted) if wanted else f"none of {CPU_FLAGS_CHECKED}")


def large_map_main(args) -> int:
    if args.from_json:
        report = json.loads(args.from_json.read_text())
        text = large_map_markdown(report)
        print(text)
        if not args.no_write:
            write_markdown_section(args.out, "large-maps", "Large maps", text)
            print(f"\nwrote the Large maps section of {args.out}")
        return 0
    if args.tile_probe:
        probe = tile_probe(args)
        probe["command"] = _command()
        probe["code"] = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"],
                                       capture_output=True, text=True).stdout.strip()
        _add_to_large_report(args, "tile_probe", probe)
        return 0
    if args.screen_scaling:
        scaling = screening_scaling(args)
        scaling["command"] = _command()
        scaling["load_average"] = os.getloadavg()[0]
        print(json.dumps(scaling, indent=1))
        _add_to_large_report(args, "scaling", scaling)
        return 0
    report = _recorded(large_map_run, args)
    report["tracks"], report["track_steps"] = args.tracks, args.track_steps
    print(json.dumps({k: v for k, v in report.items() if k not in ("global", "tracking")}, indent=1))
    if args.prepare_only:
        return 0
    text = large_map_markdown(report)
    print(text)
    if not args.no_write:
        args.large_json.parent.mkdir(parents=True, exist_ok=True)
        args.large_json.write_text(json.dumps(report, indent=1) + "\n")
        write_markdown_section(args.out, "large-maps", "Large maps", text)
        print(f"\nwrote the Large maps section of {args.out} and {args.large_json}")
    return 0


def _command() -> str:
    return ".venv/bin/python bench/node.py " + " ".join(sys.argv[1:])


def _recorded(run, args) -> dict:
    """run(args)'s report with what it ran on: load before / after, date, machine, CPU flags,
    the command and the commit."""
    load_before = os.getloadavg()[0]
    report = run(args)
    report["load_average"] = [load_before, os.getloadavg()[0]]
    report["date"] = datetime.date.today().isoformat()
    report["machine"] = f"{platform.machine()}, {os.cpu_count()} CPU threads, no GPU used"
    report["cpu_flags"] = cpu_flags()
    report["command"] = _command()
    report["commit"] = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                                      text=True).stdout.strip()
    report["dirty"] = code_dirty(REPO)
    return report


def _add_to_large_report(args, key: str, value: dict) -> None:
    """Store `value` under `key` in the saved --large-map report and re-render its section."""
    if args.large_json.is_file() and not args.no_write:
        report = json.loads(args.large_json.read_text())
        report[key] = value
        args.large_json.write_text(json.dumps(report, indent=1) + "\n")
        write_markdown_section(args.out, "large-maps", "Large maps", large_map_markdown(report))
        print(f"added to {args.large_json} and the Large maps section of {args.out}")


def place_search_run(args) -> dict:
    """The relocalizer as the node runs it by default: the product recipe
    (config/relocalization.yaml), BEV place search + fine stage starts, screen_keep; on the same
    town and queries as --large-map. Global queries with no prior, then tracks with odometry; the
    first --exhaustive queries are also registered against every submap (screen_keep 0, no
    place search) for the success rate to compare with."""
    import torch
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    from cvsd_model.config import load_config
    from cvsd_model.registration import Registrator
    from cvsd_ros.bev_search import BevSettings
    from cvsd_ros.map_cache import MapCache
    from cvsd_ros.relocalizer import MapSettings, QueryJob, Relocalizer
    from cvsd_ros.tracking import SearchSettings

    data = large_map_data(args)
    map_points = data["map_points"]
    settings = MapSettings(**LARGE_MAP_SETTINGS)
    recipe_file = REPO / "config" / "relocalization.yaml"
    registrator = Registrator(load_config(recipe_file))
    cache = MapCache(args.cache_dir / "maps", log=lambda m: print(m, flush=True))
    reloc = Relocalizer(registrator, settings, min_confidence=args.min_confidence, screen_keep=args.keep,
                        search=SearchSettings(), map_cache=cache, place_search=BevSettings())
    report: dict = {"settings": LARGE_MAP_SETTINGS, "recipe_file": "config/relocalization.yaml", "keep": args.keep, "exhaustive": args.exhaustive,
                    "min_confidence": args.min_confidence, "query_kind": args.query_kind, "threads": args.threads,
                    "size_m": args.size_m, "town_seed": args.town_seed, "map_points": int(len(map_points)),
                    "place_search": "bev " + repr(BevSettings()), "bev_candidates": BevSettings().candidates}
    print(f"map: {len(map_points)} points; preparing (cache {args.cache_dir / 'maps'}) ...", flush=True)
    t0 = time.perf_counter()
    prepared = reloc.load_map(map_points, "large-map")
    report["prepare_seconds"] = time.perf_counter() - t0
    report["cache_hit"] = bool(reloc.stats().map_cache_hits)
    report["describe_seconds"] = prepared.describe_seconds
    report["submaps"] = len(prepared.submaps)
    queries = _split(data["query_points"], data["query_sizes"])
    rows = []
    for k, (points, T_true) in enumerate(tqdm(list(zip(queries, data["query_poses"])), desc="global", unit="query")):
        reloc.set_hint(None)
        loc = reloc.localize(QueryJob(points=points))
        rte, rre = _errors(loc.T_map_base, T_true)
        row = {"query": k, "seconds": loc.registration_seconds, "rte_m": rte, "rre_deg": rre,
               "success": bool(rte <= 1.0 and rre <= 2.0), "accepted": loc.accepted, "confidence": loc.confidence,
               "searched": loc.submaps_searched, "search": loc.search.reason, "timings": loc.timings,
               "place_rank": _place_rank(reloc, points, T_true)}
        if k < args.exhaustive:
            row.update(_every_submap(reloc, points, T_true))
        rows.append(row)
    report["global"] = rows
    track_points = _split(data["track_points"], data["track_sizes"])
    tracks = []
    for j in tqdm(range(args.tracks), desc="tracks", unit="track"):
        reloc.set_hint(None)
        for k in range(args.track_steps):
            i = j * args.track_steps + k
            loc = reloc.localize(QueryJob(points=track_points[i], T_odom_base=data["track_odom"][i]))
            rte, rre = _errors(loc.T_map_base, data["track_true"][i])
            tracks.append({"track": j, "step": k, "search": loc.search.reason, "seconds": loc.registration_seconds,
                           "searched": loc.submaps_searched, "success": bool(rte <= 1.0 and rre <= 2.0),
                           "accepted": loc.accepted, "verdict": loc.verdict, "timings": loc.timings})
            if loc.search.reason == "global":
                tracks[-1]["place_rank"] = _place_rank(reloc, track_points[i], data["track_true"][i])
            if args.exhaustive_missed and loc.search.reason == "global" and not (loc.accepted and tracks[-1]["success"]):
                tracks[-1].update(_every_submap(reloc, track_points[i], data["track_true"][i]))
    if args.exhaustive_missed:
        for row, points, T_true in zip(rows, queries, data["query_poses"]):
            if not (row["accepted"] and row["success"]) and "exhaustive_success" not in row:
                row.update(_every_submap(reloc, points, T_true))
    report["tracking"] = tracks
    return report


def _place_rank(reloc, points, T_true, within_m: float = 4.0) -> int:
    """Rank (1 = first) of the true position among the BEV search's places for this query
    (within `within_m`, two cells), 0 if it returned none there. Untimed: run after localize."""
    import math

    places = reloc._bev.locate(points)
    return next((k + 1 for k, p in enumerate(places)
                 if math.hypot(p.x - T_true[0, 3], p.y - T_true[1, 3]) < within_m), 0)


def _every_submap(reloc, points, T_true) -> dict:
    """The query registered against every submap (no place search, no screening), from no prior;
    the relocalizer's search state is left as it was."""
    from cvsd_ros.relocalizer import QueryJob

    place, keep, policy = reloc._bev, reloc.screen_keep, reloc.policy
    reloc._bev, reloc.screen_keep = None, 0
    reloc.policy = type(policy)(policy.settings, policy.map_extent)
    try:
        full = reloc.localize(QueryJob(points=points))
    finally:
        reloc._bev, reloc.screen_keep, reloc.policy = place, keep, policy
    erte, erre = _errors(full.T_map_base, T_true)
    return {"exhaustive_seconds": full.registration_seconds,
            "exhaustive_success": bool(erte <= 1.0 and erre <= 2.0 and full.accepted),
            "exhaustive_any_success": bool(erte <= 1.0 and erre <= 2.0)}


def place_search_markdown(r: dict) -> str:
    g, t = r["global"], [x for x in r["tracking"] if x["search"] == "tracking"]
    starts = [x for x in r["tracking"] if x["search"] == "global"]   # a track's scans before its first fix
    ex = [x for x in g[:r.get("exhaustive", len(g))] if "exhaustive_success" in x]
    missed = [x for x in g + starts if "exhaustive_success" in x and not (x["success"] and x["accepted"])]
    wrong = sum(1 for x in g + r["tracking"] if x["accepted"] and not x["success"])
    med = lambda xs: float(np.median(xs)) if xs else float("nan")  # noqa: E731
    lines = [
        f"`{r['command']}` ({r['date']}, {r['machine']}; {r['cpu_flags']}; load average "
        f"{r['load_average'][0]:.1f} -> {r['load_average'][1]:.1f}, so times are upper bounds of an idle machine). "
        "The relocalizer as register_node runs it by default: FPFH descriptors through this project's pipeline "
        "with the product recipe `config/relocalization.yaml` (not CVSD-Reg), BEV place search "
        "(cvsd_ros/bev_search.py) and fine-stage starts, screen_keep "
        f"{r['keep']}, min_confidence {r['min_confidence']}. Map: the --large-map town ({r['size_m']:g} m, "
        f"{r['map_points']:,} points), **{r['submaps']} submaps** of the node's layout; prepared in "
        f"{r['prepare_seconds']:.0f} s ({'from the map cache' if r['cache_hit'] else 'described now'}; "
        f"describing took {r['describe_seconds']:.0f} s). Queries: the same {len(g)} crops; success = 1 m / 2 deg "
        "and accepted.",
        "",
        "| | value |", "|---|---:|",
        f"| global, no prior: success (accepted and within 1 m / 2 deg) | {sum(x['success'] and x['accepted'] for x in g)} / {len(g)} |",
        f"| global: time per query, median / max | {med([x['seconds'] for x in g]):.2f} / {max(x['seconds'] for x in g):.2f} s |",
        f"| tracks' scans before their first fix (global, no prior): success | "
        f"{sum(x['success'] and x['accepted'] for x in starts)} / {len(starts)} "
        f"(time median / max {med([x['seconds'] for x in starts]):.2f} / "
        f"{max([x['seconds'] for x in starts] or [float('nan')]):.2f} s) |",
    ]
    if missed:
        lines.append(f"| global queries the place search missed, registered against every submap: success | "
                     f"{sum(x['exhaustive_success'] for x in missed)} / {len(missed)} "
                     f"({med([x['exhaustive_seconds'] for x in missed]):.0f} s each) |")
    if ex:
        lines += [
            f"| the same first {len(ex)} queries: place search / every submap registered | "
            f"{sum(x['success'] and x['accepted'] for x in ex)} / {sum(x['exhaustive_success'] for x in ex)} "
            f"of {len(ex)} |",
            f"| every submap registered: time per query, median | {med([x['exhaustive_seconds'] for x in ex]):.1f} s |"]
    lines += [
        f"| tracking with odometry: success | {sum(x['success'] and x['accepted'] for x in t)} / {len(t)} |",
        f"| tracking: time per query, median / max | {med([x['seconds'] for x in t]):.2f} / "
        f"{max([x['seconds'] for x in t] or [float('nan')]):.2f} s |",
        f"| accepted poses outside 1 m / 2 deg (all queries) | {wrong} |",
    ]
    ranks = [x["place_rank"] for x in g + starts if "place_rank" in x]
    if ranks:
        count = {rank: ranks.count(rank) for rank in sorted(set(ranks))}
        text = ", ".join(f"{'not returned' if rank == 0 else f'#{rank}'}: {n}" for rank, n in count.items())
        lines.append(f"| the true place's rank among the BEV search's {r.get('bev_candidates', '?')} places "
                     f"(global searches) | {text} |")
    # Where the time goes (Localization.timings), median seconds per step over the queries that ran it.
    for label, rows in (("global", g), ("tracking", t)):
        steps = {}
        for x in rows:
            for name, value in (x.get("timings") or {}).items():
                steps.setdefault(name, []).append(value)
        if steps:
            text = ", ".join(f"{name} {med(v):.2f} s ({len(v)} of {len(rows)})" for name, v in steps.items())
            lines.append(f"| {label}: median per step (queries that ran it) | {text} |")
    return "\n".join(lines)


def place_search_main(args) -> int:
    report = _recorded(place_search_run, args)
    text = place_search_markdown(report)
    print(text)
    if not args.no_write:
        path = REPO / "bench" / "results" / "node_place_search.json"
        path.write_text(json.dumps(report, indent=1) + "\n")
        write_markdown_section(args.out, "place-search", "Large maps: place search (the node's default)", text)
        print(f"\nwrote the place-search section of {args.out} and {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", choices=("default", "fast"), default="default",
                        help="default: the node's own (config/register_node.yaml: product recipe "
                             "config/relocalization.yaml with pose verification, BEV place search); "
                             "fast: the tests' reduced recipe on top")
    parser.add_argument("--rate", type=float, default=10.0, help="query rate of the stream, Hz (default 10)")
    parser.add_argument("--duration", type=float, default=60.0, help="stream length, s (default 60)")
    parser.add_argument("--isolated", type=int, default=5, help="queries in the isolated phase (default 5)")
    parser.add_argument("--frames", type=int, default=10, help="distinct scans cycled through (default 10)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks.md")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "node.json")
    parser.add_argument("--no-write", action="store_true", help="print only; leave docs and results alone")
    parser.add_argument("--from-json", type=Path, help="re-render the Node section from a saved report")
    large = parser.add_argument_group("large map (--large-map: the relocalizer on a simulated 1 km town)")
    large.add_argument("--large-map", action="store_true", help="run the large-map bench instead of the node phases")
    large.add_argument("--place-search", action="store_true",
                       help="the large-map town through the node's default: product recipe + BEV place search")
    large.add_argument("--size-m", type=float, default=500.0)
    large.add_argument("--town-seed", type=int, default=7)
    large.add_argument("--queries", type=int, default=12, help="global queries (default 12)")
    large.add_argument("--exhaustive", type=int, default=4,
                       help="of those, how many are also registered against every submap (default 4)")
    large.add_argument("--exhaustive-missed", action="store_true",
                       help="--place-search: register every global query the place search did not answer "
                            "(global set and track starts) against every submap")
    large.add_argument("--keep", type=int, default=3, help="screen_keep: submaps registered after screening")
    large.add_argument("--tracks", type=int, default=3)
    large.add_argument("--track-steps", type=int, default=4)
    large.add_argument("--query-kind", choices=("scan", "crop"), default="scan",
                       help="scan: live scans ray-cast at unvisited poses (default); crop: the labelled variant"
                            " of map points around the pose")
    large.add_argument("--query-sensors", default="vlp16,hdl32e,os1_128,solid_state",
                       help="sensor kinds of the live queries, cycled (the map is a 32-beam drive)")
    large.add_argument("--min-confidence", type=float, default=0.9)
    large.add_argument("--threads", type=int, default=1,
                       help="torch / Open3D threads (1: on two shared cores, more threads were slower)")
    large.add_argument("--cache-dir", type=Path, default=Path.home() / ".cache" / "cvsd_ros",
                       help="maps/ (the MapCache) and bench/ (the simulated data) live here")
    large.add_argument("--prepare-only", action="store_true", help="build the data and the map cache, then stop")
    large.add_argument("--screen-scaling", action="store_true",
                       help="time the screen at the submap count of a --scaling-size-m town and add it to --large-json")
    large.add_argument("--scaling-size-m", type=float, default=1000.0)
    large.add_argument("--tile-probe", action="store_true",
                       help="register queries against one tile centred on the truth (100 m vs 60 m); add to --large-json")
    large.add_argument("--probe-queries", type=int, default=8)
    large.add_argument("--large-json", type=Path, default=REPO / "bench" / "results" / "node_large_map.json")
    args = parser.parse_args(argv)
    if args.place_search:
        return place_search_main(args)
    if args.large_map:
        # Before Open3D / torch start their thread pools.
        os.environ["OMP_NUM_THREADS"] = str(args.threads)
        return large_map_main(args)
    if args.from_json:
        report = json.loads(args.from_json.read_text())
    else:
        report = _recorded(run, args)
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
