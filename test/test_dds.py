"""Large clouds between processes: the Fast DDS large-data profile (cvsd_ros.dds,
config/fastdds_large_data.xml) and the node's query subscription with its defaults.

A child process publishes 20 full-size real Ouster OS-1-128 scans (107k points, 1.7 MB each) at
10 Hz with a reliable publisher, as a driver or `cvsd-bag play` does; register_node runs as its
own process and the test counts the scans it received from its /diagnostics
(`queries_received`). No map is loaded: every received scan is counted, none is registered.

Measure every setting (node QoS x profile) several times, as in the issue's table:
    .venv/bin/python test/test_dds.py --measure 3
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from conftest import REPO, SHARED_DATA, ros_env

from cvsd_ros import dds

SCANS = [SHARED_DATA / "ouster" / f"OS-1-128_v2.3.0_1024x10_lb_n3_scan{i}.npy" for i in (1, 2, 3)]
NUM_SCANS = 20
NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"

PUBLISHER = textwrap.dedent("""
    import sys, time
    import numpy as np
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from cvsd_ros.pointcloud2 import array_to_cloud, ns_to_stamp

    count, files = int(sys.argv[1]), sys.argv[2:]
    rclpy.init()
    node = rclpy.create_node("ouster_driver_stand_in")
    pub = node.create_publisher(PointCloud2, "/os_cloud_node/points",
                                QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    clouds = [array_to_cloud(np.load(f), "os_sensor") for f in files]
    print("cloud bytes", len(clouds[0].data), flush=True)
    deadline = time.monotonic() + 90.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    if pub.get_subscription_count() == 0:
        print("no subscriber matched", flush=True)
        sys.exit(3)
    time.sleep(1.0)  # let the node settle its query subscription (query_qos auto may re-create it)
    start = time.monotonic()
    for i in range(count):
        cloud = clouds[i % len(clouds)]
        cloud.header.stamp = ns_to_stamp(node.get_clock().now().nanoseconds)
        pub.publish(cloud)
        time.sleep(max(0.0, start + (i + 1) * 0.1 - time.monotonic()))  # 10 Hz, like the sensor
    acked = pub.wait_for_all_acked(Duration(seconds=10))
    print("published", count, "acked", acked, flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")


# ------------------------------------------------------------------------------- profile module

def test_profile_is_found_in_the_checkout():
    path = dds.large_data_profile_path()
    assert path == REPO / "config" / "fastdds_large_data.xml" and path.is_file()


def test_use_large_data_profile_sets_both_fast_dds_variables():
    env: dict[str, str] = {}
    chosen = dds.use_large_data_profile(env)
    assert chosen == str(REPO / "config" / "fastdds_large_data.xml")
    assert env == {"FASTRTPS_DEFAULT_PROFILES_FILE": chosen, "FASTDDS_DEFAULT_PROFILES_FILE": chosen}


@pytest.mark.parametrize("name", dds.PROFILE_ENV_VARS)
def test_use_large_data_profile_never_overrides_the_users_profile(name):
    env = {name: "/etc/my_fastdds.xml"}
    assert dds.use_large_data_profile(env) == "/etc/my_fastdds.xml"
    assert env == {name: "/etc/my_fastdds.xml"}


def test_an_empty_variable_counts_as_unset():
    env = {"FASTRTPS_DEFAULT_PROFILES_FILE": ""}
    assert dds.use_large_data_profile(env).endswith("fastdds_large_data.xml")
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"].endswith("fastdds_large_data.xml")


def test_the_node_does_not_choose_the_profile():
    """Users choose the middleware configuration: the node must not set the profile itself."""
    source = (REPO / "cvsd_ros" / "register_node.py").read_text()
    assert "use_large_data_profile" not in source and "DEFAULT_PROFILES_FILE" not in source


def test_profile_xml_declares_a_16_mb_shm_segment_and_udp_as_the_default_participant():
    root = ET.parse(REPO / "config" / "fastdds_large_data.xml").getroot()
    descriptors = {d.findtext(f"{NS}transport_id"): d for d in root.iter(f"{NS}transport_descriptor")}
    kinds = {tid: d.findtext(f"{NS}type") for tid, d in descriptors.items()}
    assert sorted(kinds.values()) == ["SHM", "UDPv4"]
    shm = next(d for d in descriptors.values() if d.findtext(f"{NS}type") == "SHM")
    assert int(shm.findtext(f"{NS}segment_size")) == 16 * 1024 * 1024
    udp = next(d for d in descriptors.values() if d.findtext(f"{NS}type") == "UDPv4")
    assert int(udp.findtext(f"{NS}sendBufferSize")) >= 4 * 1024 * 1024
    assert int(udp.findtext(f"{NS}receiveBufferSize")) >= 4 * 1024 * 1024
    participants = list(root.iter(f"{NS}participant"))
    assert len(participants) == 1 and participants[0].get("is_default_profile") == "true"
    rtps = participants[0].find(f"{NS}rtps")
    assert rtps.findtext(f"{NS}useBuiltinTransports") == "false"
    used = [t.text for t in rtps.find(f"{NS}userTransports").iter(f"{NS}transport_id")]
    assert sorted(used) == sorted(descriptors)


def test_fast_dds_loads_the_profile_and_creates_the_16_mb_segment(tmp_path):
    """What Fast DDS itself makes of the file: a process with the profile maps a shared-memory
    segment of at least 16 MB (the default one is 512 KB), one without it does not."""
    probe = textwrap.dedent("""
        import os, rclpy
        rclpy.init()
        node = rclpy.create_node("profile_probe")
        mapped = [line.split()[-1] for line in open("/proc/self/maps") if "/dev/shm/fastrtps_" in line]
        sizes = {p: os.path.getsize(p) for p in set(mapped) if os.path.exists(p) and not p.endswith("_el")}
        print(max(sizes.values(), default=0))
        node.destroy_node(); rclpy.shutdown()
    """)
    sizes = {}
    for with_profile in (True, False):
        env = _dds_env(with_profile, domain_id=_domain_id(5))
        result = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        sizes[with_profile] = int(result.stdout.split()[-1])
    assert sizes[True] >= 16 * 1024 * 1024, sizes
    assert 0 < sizes[False] < 16 * 1024 * 1024, sizes


# ------------------------------------------------------------------------------- cross-process

def _domain_id(offset: int = 0) -> int:
    """A domain of this test run's own (other sessions may run tests on this machine)."""
    return 120 + (os.getpid() + offset) % 100


def _dds_env(with_profile: bool, domain_id: int) -> dict[str, str]:
    env = ros_env(domain_id=domain_id, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for name in dds.PROFILE_ENV_VARS:
        env.pop(name, None)
    if with_profile:
        dds.use_large_data_profile(env)
    return env


def count_received_scans(node_args: list[str], with_profile: bool, domain_id: int,
                         count: int = NUM_SCANS) -> tuple[int, str]:
    """Start register_node (`node_args` after its defaults) and the publisher child, both with or
    without the large-data profile; returns (queries_received, the node's log)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    env = _dds_env(with_profile, domain_id)
    node = subprocess.Popen(
        [sys.executable, "-m", "cvsd_ros.register_node", "--ros-args",
         "-r", "query_points:=/os_cloud_node/points", *node_args],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(count), *map(str, SCANS)],
                                 env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    received: list[int] = []
    try:
        listener = rclpy.create_node("dds_test_listener", context=context)

        def on_diagnostics(msg):
            for status in msg.status:
                if status.name.startswith("register_node"):
                    values = {kv.key: kv.value for kv in status.values}
                    if "queries_received" in values:
                        received.append(int(values["queries_received"]))

        listener.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        deadline = time.monotonic() + 150.0
        while publisher.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            if node.poll() is not None:
                break
        # the node's counters after the last scan: wait for them to reach `count` or to stop moving
        settle_until = time.monotonic() + 4.0
        last = received[-1] if received else -1
        while node.poll() is None and time.monotonic() < min(settle_until, deadline + 10):
            executor.spin_once(timeout_sec=0.1)
            if received and received[-1] != last:
                last, settle_until = received[-1], time.monotonic() + 4.0
            if received and received[-1] >= count:
                break
        executor.shutdown()
        listener.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        if publisher.poll() is None:
            publisher.send_signal(signal.SIGINT)
        pub_out = publisher.communicate(timeout=30)[0]
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
        try:
            node_out = node.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            node.kill()
            node_out = node.communicate()[0]
    assert publisher.returncode == 0, f"publisher: {pub_out}\nnode: {node_out[-3000:]}"
    assert f"published {count}" in pub_out, pub_out
    assert received, f"no diagnostics from the node\n{node_out[-3000:]}"
    return max(received), node_out


@pytest.fixture(scope="module")
def ouster_scans(shared_data):
    missing = [p for p in SCANS if not p.is_file()]
    if missing:
        pytest.skip(f"Ouster scans not found: {missing}")
    return SCANS


def test_full_size_scans_from_another_process_all_reach_the_node_with_its_defaults(ouster_scans):
    """The issue's case: a reliable publisher in another process, the node with its defaults
    (query_qos auto) and no Fast DDS profile anywhere. Every scan must arrive."""
    received, log = count_received_scans([], with_profile=False, domain_id=_domain_id(1))
    assert received == NUM_SCANS, f"{received} of {NUM_SCANS} scans received\n{log[-3000:]}"


def test_a_sensor_data_subscriber_gets_every_scan_with_the_large_data_profile(ouster_scans):
    """Best effort (query_qos sensor_data) loses most 1.7 MB scans over Fast DDS's defaults;
    with the large-data profile in both processes it gets all of them."""
    received, log = count_received_scans(["-p", "query_qos:=sensor_data"], with_profile=True,
                                         domain_id=_domain_id(2))
    assert received == NUM_SCANS, f"{received} of {NUM_SCANS} scans received\n{log[-3000:]}"


def _measure(repeats: int) -> None:
    settings = [("defaults (query_qos auto)", []), ("query_qos reliable", ["-p", "query_qos:=reliable"]),
                ("query_qos sensor_data", ["-p", "query_qos:=sensor_data"])]
    print(f"{NUM_SCANS} scans of {SCANS[0].name} ({os.path.getsize(SCANS[0]) / 1e6:.1f} MB npy) at 10 Hz, "
          "reliable publisher in another process; scans received by register_node per run")
    print("| node setting | Fast DDS profile | received (each run) |\n|---|---|---|")
    run = 0
    for label, args in settings:
        for with_profile in (False, True):
            counts = []
            for _ in range(repeats):
                run += 1
                counts.append(count_received_scans(args, with_profile, domain_id=_domain_id(10 + run))[0])
            profile = "fastdds_large_data.xml (both)" if with_profile else "none (Fast DDS defaults)"
            print(f"| {label} | {profile} | {', '.join(map(str, counts))} |", flush=True)


if __name__ == "__main__":
    import argparse

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--measure", type=int, default=3, metavar="REPEATS")
    _measure(parser.parse_args().measure)
