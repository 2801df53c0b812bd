"""cvsd-demo: the whole product on one machine, from nothing.

1. writes a simulated demo bag (cvsd_ros.bag: /map_points, /velodyne_points at 10 Hz,
   /ground_truth/pose), unless --bag names an existing one;
2. starts register_node as its own process, exactly as a user would:
   register_node --ros-args --params-file config/register_node.yaml
                 -r query_points:=/velodyne_points -r map_points:=/map_points -p query_qos:=reliable
   (reliable because the bag player publishes reliably: see the note in README / register_node);
3. plays the map, waits until the node has described it, then plays the scans and ground truth;
4. prints one row per registered scan (stamp, x, y, yaw, error against ground truth, confidence)
   and a summary, and draws the run (cvsd_ros.run_plot: the map from above with the accepted
   poses coloured by confidence and the rejected scans marked, confidence and latency over time)
   to --plot (default cvsd_demo.png);
5. exits 1 when the demo went wrong: the node died or registered nothing, fewer than 90 % of
   the scans it registered got a published pose within 0.5 m / 1 deg of the ground truth
   (ACCEPTANCE), or any published pose is more than 1 m off. A rejected scan counts against the
   90 %: a node that publishes nothing is not right.

Scans arrive faster than a CPU registers them; the node keeps only the newest waiting scan, so
at --rate 1 most scans are skipped (shown in the summary); the default --rate 0.05 registers
most of them on a CPU.

DDS: unless the user has set them, the demo sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
ROS_DOMAIN_ID of its own for itself and its children, so the demo never talks to robots on the
network, and the Fast DDS large-data profile (config/fastdds_large_data.xml, cvsd_ros.dds) for
both processes. (The node itself never sets these.)
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from cvsd_model.geometry import relative_errors
from cvsd_ros.bag import pose_to_matrix
from cvsd_ros.pointcloud2 import stamp_to_ns

DEMO_NODE = "register_node"
# The demo passes when at least this share of the registered scans got a published pose within
# (translation m, rotation deg) of the ground truth, and no published pose is off by more than
# WRONG_POSE_M.
ACCEPTANCE = {"share": 0.9, "translation_m": 0.5, "rotation_deg": 1.0}
WRONG_POSE_M = 1.0


def _stamp_text(ns: int) -> str:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nanosec:09d}"


def _yaw_deg(T: np.ndarray) -> float:
    return math.degrees(math.atan2(T[1, 0], T[0, 0]))


def local_dds_environment(environ: dict[str, str]) -> dict[str, str]:
    """Keep the demo on this machine: localhost discovery and an own domain, unless set."""
    if "ROS_AUTOMATIC_DISCOVERY_RANGE" not in environ:
        environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if "ROS_DOMAIN_ID" not in environ:
        environ["ROS_DOMAIN_ID"] = str(20 + os.getpid() % 80)
    return environ


def _large_data_profile(environ: dict[str, str]) -> str:
    """Use the Fast DDS large-data profile (cvsd_ros.dds) unless the user set one; never fatal."""
    from cvsd_ros.dds import use_large_data_profile

    try:
        return use_large_data_profile(environ)
    except FileNotFoundError as exc:
        print(f"cvsd-demo: {exc}; using Fast DDS defaults", file=sys.stderr)
        return "Fast DDS defaults"


class DemoListener:
    """Records the node's poses and diagnostics and the ground truth (runs in a spin thread)."""

    def __init__(self, node, node_name: str):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped

        self.lock = threading.Lock()
        self.poses: dict[int, np.ndarray] = {}        # query stamp -> published T_map_query
        self.ground_truth: dict[int, np.ndarray] = {}
        self.results: dict[int, dict[str, str]] = {}  # query stamp -> diagnostics values
        self.latest: dict[str, str] = {}
        self.latest_at = -math.inf
        node.create_subscription(PoseStamped, f"/{node_name}/pose", self._on_pose, 50)
        node.create_subscription(PoseStamped, "/ground_truth/pose", self._on_truth, 50)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self.node_name = node_name

    def _on_pose(self, msg) -> None:
        with self.lock:
            self.poses[stamp_to_ns(msg.header.stamp)] = pose_to_matrix(msg.pose)

    def _on_truth(self, msg) -> None:
        with self.lock:
            self.ground_truth[stamp_to_ns(msg.header.stamp)] = pose_to_matrix(msg.pose)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if not status.name.startswith(f"{self.node_name}:"):
                continue
            values = {kv.key: kv.value for kv in status.values}
            values["message"] = status.message
            with self.lock:
                self.latest, self.latest_at = values, time.monotonic()
                stamp = values.get("last_query_stamp", "")
                if stamp and values.get("state") in ("localized", "low_confidence", "registration_failed"):
                    sec, _, nanosec = stamp.partition(".")
                    self.results.setdefault(int(sec) * 1_000_000_000 + int(nanosec), values)

    def state(self) -> dict[str, str]:
        return self.state_with_time()[0]

    def state_with_time(self) -> tuple[dict[str, str], float]:
        with self.lock:
            return dict(self.latest), self.latest_at


def _wait(condition, timeout: float, process: subprocess.Popen) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        if process.poll() is not None:
            return False
        time.sleep(0.1)
    return condition()


def _tail(path: Path, lines: int = 30) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cvsd-demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--bag", type=Path, help="demo bag to play (made here if it does not exist); "
                                                 "default: a new one in a temporary folder")
    parser.add_argument("--frames", type=int, default=10, help="scans in a new demo bag (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of a new demo bag's town (default 0)")
    parser.add_argument("--rate", type=float, default=0.05,
                        help="playback speed, 1 = real time (10 Hz scans); default 0.05, a scan every 2 s, "
                             "about what one CPU registration takes")
    parser.add_argument("--params-file", type=Path,
                        help="node parameters (default: config/register_node.yaml of this package)")
    parser.add_argument("--map-timeout", type=float, default=300.0,
                        help="seconds to wait for the node to describe the map (default 300)")
    parser.add_argument("--timeout", type=float, default=300.0,
                        help="seconds to wait for the last registration after playback (default 300)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder (bag and node log)")
    parser.add_argument("--plot", default="cvsd_demo.png", metavar="FILE.png",
                        help="picture of the run (default cvsd_demo.png; '' for none)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.rate > 0:
        print("cvsd-demo: --rate must be > 0", file=sys.stderr)
        return 2
    local_dds_environment(os.environ)  # this process and, through it, the node's
    profile = _large_data_profile(os.environ)  # both processes: the bag player's clouds are 1-2 MB

    from cvsd_ros import bag as bagtool
    from cvsd_ros.register_node import RegisterNodeError, default_params_file

    workdir = Path(tempfile.mkdtemp(prefix="cvsd_demo_"))
    bag_path = args.bag or workdir / "demo_bag"
    try:
        params_file = args.params_file or default_params_file()
    except RegisterNodeError as exc:
        print(f"cvsd-demo: {exc}", file=sys.stderr)
        return 2
    print(f"cvsd-demo: ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']} "
          f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
          f"Fast DDS profile: {profile}")
    if not bag_path.exists():
        try:
            demo = bagtool.write_demo_bag(bag_path, frames=args.frames, seed=args.seed, progress=False)
        except ValueError as exc:
            print(f"cvsd-demo: cannot make the demo bag: {exc}", file=sys.stderr)
            return 2
        print(f"cvsd-demo: wrote {bag_path}: map of {len(demo.map_points)} points, "
              f"{len(demo.query_points)} scans")
    node_log = workdir / "register_node.log"
    # The bag player publishes reliably; a reliable subscription then gets every scan between
    # processes (best effort loses most large clouds over Fast DDS's default UDP/SHM buffers).
    # The demo bag has no TF: its scans are the robot's base frame (static identity extrinsic).
    # Its stamps are the recorded ones, so the node runs on the bag's /clock (use_sim_time) and
    # max_scan_age ages scans by bag time, as on a robot replaying a bag.
    command = [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args", "--params-file", str(params_file),
               "-r", f"query_points:={bagtool.QUERY_TOPIC}", "-r", f"map_points:={bagtool.MAP_TOPIC}",
               "-p", "query_qos:=reliable", "-p", "extrinsic_source:=static", "-p", "use_sim_time:=true"]
    print("cvsd-demo: starting " + " ".join(["register_node"] + command[3:]))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_file = open(node_log, "w")
    process = subprocess.Popen(command, env=env, stdout=log_file, stderr=subprocess.STDOUT)

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node("cvsd_demo")
    listener = DemoListener(node, DEMO_NODE)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    failure = ""
    try:
        bagtool.play_bag(bag_path, node, topics=[bagtool.MAP_TOPIC], wait_for_subscribers=30.0, progress=False,
                         clock=True)
        print("cvsd-demo: map published; waiting for the node to describe it ...")
        if not _wait(lambda: listener.state().get("state") in ("waiting_for_query", "localized", "low_confidence"),
                     args.map_timeout, process):
            failure = "the node died" if process.poll() is not None else \
                f"the node did not report a ready map in {args.map_timeout:.0f} s ({listener.state().get('message', 'no diagnostics')})"
        else:
            print(f"cvsd-demo: {listener.state().get('message', '')}; playing scans at rate {args.rate}")
            bagtool.play_bag(bag_path, node, topics=[bagtool.QUERY_TOPIC, bagtool.GT_TOPIC],
                             rate=args.rate, wait_for_subscribers=10.0, delay=1.0, progress=False, clock=True)

            played_at = time.monotonic()

            def settled() -> bool:
                # Idle as seen by a diagnostics message sent well after the last scan went out.
                state, received_at = listener.state_with_time()
                return (received_at > played_at + 1.0 and state.get("queries_pending") == "0"
                        and state.get("worker_busy") == "False")

            if not _wait(settled, args.timeout, process):
                failure = "the node died" if process.poll() is not None else \
                    f"registrations still running after {args.timeout:.0f} s"
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        time.sleep(0.3)  # the last pose/diagnostics in flight
        died = process.poll() is not None
        if not died:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        log_file.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        spinner.join(timeout=5)

    status, outcomes, skipped = _report(listener, died=died, returncode=process.returncode, failure=failure,
                                        node_log=node_log)
    if args.plot and outcomes:
        from cvsd_ros.run_plot import plot_run

        _, _, map_points = next(bagtool.read_pointclouds(bag_path, bagtool.MAP_TOPIC))
        min_confidence = _float(listener.state().get("min_confidence", "nan"))
        plot_run(map_points, outcomes, args.plot, title=f"cvsd-demo: {bag_path.name}", min_confidence=min_confidence,
                 skipped=skipped)
        print(f"cvsd-demo: picture of the run in {args.plot}")
    if args.keep or status != 0:
        print(f"cvsd-demo: bag and node log kept in {workdir}")
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    return status


def _float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def _report(listener: DemoListener, *, died: bool, returncode: int | None, failure: str,
            node_log: Path) -> tuple[int, list, int]:
    """Print the table and summary; (exit status, ScanOutcome per registered scan, scans skipped)."""
    from cvsd_ros.run_plot import ScanOutcome

    with listener.lock:
        results = dict(listener.results)
        poses = dict(listener.poses)
        truth = dict(listener.ground_truth)
        final = dict(listener.latest)
    header = f"{'stamp':>20} {'x [m]':>9} {'y [m]':>9} {'yaw [deg]':>9} {'err [m]':>8} {'err [deg]':>9} " \
             f"{'confidence':>10}  result"
    print()
    print(header)
    print("-" * len(header))
    errors, outcomes = [], []
    for stamp in sorted(set(results) | set(poses)):
        values = results.get(stamp, {})
        confidence = values.get("confidence", "?")
        T, T_truth = poses.get(stamp), truth.get(stamp)
        reference_xy = None if T_truth is None else (float(T_truth[0, 3]), float(T_truth[1, 3]))
        latency = _float(values.get("latency_ms", "nan")) / 1e3
        if T is None:
            why = "error" if values.get("state") == "registration_failed" else "below min_confidence"
            print(f"{_stamp_text(stamp):>20} {'-':>9} {'-':>9} {'-':>9} {'-':>8} {'-':>9} {confidence:>10}  "
                  f"no pose ({why})")
            outcomes.append(ScanOutcome(stamp, False, _float(confidence), latency, reference_xy=reference_xy))
            continue
        error = relative_errors(T, T_truth) if T_truth is not None else None
        if error:
            errors.append(error)
        err_m, err_deg = (f"{error[0]:.3f}", f"{error[1]:.2f}") if error else ("?", "?")
        print(f"{_stamp_text(stamp):>20} {T[0, 3]:9.2f} {T[1, 3]:9.2f} {_yaw_deg(T):9.2f} {err_m:>8} {err_deg:>9} "
              f"{confidence:>10}  pose")
        outcomes.append(ScanOutcome(stamp, True, _float(confidence), latency, (float(T[0, 3]), float(T[1, 3])),
                                    reference_xy, None if error is None else float(error[0])))
    print()
    scans = len(truth)
    registered = int(final.get("queries_registered", "0"))
    skipped = int(_float(final.get("queries_dropped", "0")) or 0)
    print(f"scans played {scans}, registered {registered}, skipped (newest wins) {final.get('queries_dropped', '?')}, "
          f"poses published {len(poses)}, below min_confidence {final.get('poses_rejected', '?')}, "
          f"bad messages {final.get('bad_messages', '?')}")
    right = 0
    if errors:
        rte, rre = np.array(errors).T
        right = int(np.sum((rte < ACCEPTANCE["translation_m"]) & (rre < ACCEPTANCE["rotation_deg"])))
        print(f"published poses vs ground truth: median {np.median(rte):.3f} m / {np.median(rre):.2f} deg, "
              f"max {rte.max():.3f} m / {rre.max():.2f} deg")
    judged = max(registered, len(outcomes))
    if judged:
        print(f"right poses (within {ACCEPTANCE['translation_m']} m & {ACCEPTANCE['rotation_deg']} deg): "
              f"{right} of {judged} registered scans ({100.0 * right / judged:.0f}%; the demo needs "
              f"{100 * ACCEPTANCE['share']:.0f}%)")
    if final:
        print(f"latency receipt -> pose: mean {final.get('latency_mean_ms', '?')} ms, max {final.get('latency_max_ms', '?')} ms; "
              f"map {final.get('map_points', '?')} points in {final.get('map_submaps', '?')} submap(s)")
    if died:
        print(f"cvsd-demo: register_node died (exit code {returncode}); its log:\n{_tail(node_log)}", file=sys.stderr)
        return 1, outcomes, skipped
    if returncode not in (0, None):
        print(f"cvsd-demo: register_node exited with code {returncode}; its log:\n{_tail(node_log)}", file=sys.stderr)
        return 1, outcomes, skipped
    if failure:
        print(f"cvsd-demo: {failure}; node log:\n{_tail(node_log)}", file=sys.stderr)
        return 1, outcomes, skipped
    if judged == 0:
        print("cvsd-demo: the node registered no scan", file=sys.stderr)
        return 1, outcomes, skipped
    wrong = [e for e in errors if e[0] > WRONG_POSE_M]
    if wrong:
        print(f"cvsd-demo: FAILED: {len(wrong)} published pose(s) more than {WRONG_POSE_M} m off "
              f"(worst {max(e[0] for e in wrong):.2f} m)", file=sys.stderr)
        return 1, outcomes, skipped
    if right < ACCEPTANCE["share"] * judged:
        print(f"cvsd-demo: FAILED: {right} of {judged} registered scans got a right pose, fewer than "
              f"{100 * ACCEPTANCE['share']:.0f}%", file=sys.stderr)
        return 1, outcomes, skipped
    return 0, outcomes, skipped


if __name__ == "__main__":
    sys.exit(main())
