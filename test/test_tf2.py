"""tf2_ros built from ../shared/ros by scripts/bootstrap.sh works in the pytest process and across
processes: a StaticTransformBroadcaster in a child process, a Buffer + TransformListener here."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import pytest

from conftest import ros_env, requires_tf2

BROADCASTER = textwrap.dedent("""
    import sys, time
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.node import Node
    from std_msgs.msg import Empty
    from tf2_ros import StaticTransformBroadcaster

    rclpy.init()
    node = Node("static_tf_child")
    done = []
    node.create_subscription(Empty, "tf_test_done", lambda _msg: done.append(1), 10)
    broadcaster = StaticTransformBroadcaster(node)
    transforms = []
    for parent, child, x, z in (("odom", "base_link", 1.5, 0.0), ("base_link", "os_sensor", 0.25, 1.0)):
        t = TransformStamped()
        t.header.stamp = node.get_clock().now().to_msg()
        t.header.frame_id, t.child_frame_id = parent, child
        t.transform.translation.x, t.transform.translation.z = x, z
        t.transform.rotation.z, t.transform.rotation.w = 0.0, 1.0
        transforms.append(t)
    broadcaster.sendTransform(transforms)
    print("sent", flush=True)
    deadline = time.monotonic() + 30.0
    while not done and time.monotonic() < deadline:   # ends itself: told to, or after 30 s
        rclpy.spin_once(node, timeout_sec=0.1)
    node.destroy_node()
    rclpy.shutdown()
    sys.exit(0 if done else 3)
""")


@requires_tf2
def test_tf2_imports_in_the_pytest_process():
    import tf2_py
    import tf2_ros
    from tf2_msgs.msg import TFMessage

    assert tf2_ros.Buffer and tf2_ros.TransformListener and tf2_ros.TransformBroadcaster
    assert ".ros/install" in tf2_py.__file__
    assert TFMessage().transforms == []


@requires_tf2
def test_static_transform_from_another_process_reaches_a_listener_here():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.time import Time
    from std_msgs.msg import Empty
    from tf2_ros import Buffer, TransformListener

    child = subprocess.Popen([sys.executable, "-c", BROADCASTER], env=ros_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = Node("tf_listener_test", context=context)
        buffer = Buffer()
        TransformListener(buffer, node, spin_thread=False)
        done = node.create_publisher(Empty, "tf_test_done", 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 30.0
        while not buffer.can_transform("odom", "os_sensor", Time()) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            assert child.poll() is None, child.communicate()
        assert buffer.can_transform("odom", "os_sensor", Time()), buffer.all_frames_as_string()
        t = buffer.lookup_transform("odom", "os_sensor", Time()).transform  # composed through base_link
        assert (t.translation.x, t.translation.y, t.translation.z) == pytest.approx((1.75, 0.0, 1.0))
        assert t.rotation.w == pytest.approx(1.0)
        while child.poll() is None and time.monotonic() < deadline + 10.0:
            done.publish(Empty())
            executor.spin_once(timeout_sec=0.1)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    out, err = child.communicate(timeout=30)
    assert child.returncode == 0, out + err
    assert "sent" in out
