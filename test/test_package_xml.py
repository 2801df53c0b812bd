"""package.xml names only dependencies that rosdep resolves on ROS 2 Jazzy (Ubuntu 24.04).

rosdistro cannot be reached from here, so the keys are listed below with where each is defined,
as read from ros/rosdistro (snapshot 8468e88c, 2026-08-22):
- ROS packages: released in jazzy/distribution.yaml (repository and version there);
- python3-*: rosdep/python.yaml, with an apt package for ubuntu noble.
Keys checked and deliberately NOT used: python3-pytorch-pip (python.yaml marks it
`migrate_eol_2025_04_30`), python3-open3d-pip, python3-transformers-pip, python3-rosbags-pip
(pip keys: rosdep runs an unpinned `pip install` into the system Python), python3-torch and
python3-open3d (apt builds far from the pinned versions; python3-open3d has no noble entry),
python3-safetensors(-pip) and small_gicp (no key at all). Those come from requirements.txt.
"""
from __future__ import annotations

from pathlib import Path

from catkin_pkg.package import parse_package

REPO = Path(__file__).resolve().parents[1]

# key: where rosdistro defines it
JAZZY_ROS_PACKAGES = {
    "rclpy": "jazzy/distribution.yaml: rclpy 7.1.11",
    "rmw_fastrtps_cpp": "jazzy/distribution.yaml: rmw_fastrtps 8.4.4",
    "sensor_msgs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "geometry_msgs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "nav_msgs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "std_msgs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "std_srvs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "diagnostic_msgs": "jazzy/distribution.yaml: common_interfaces 5.3.8",
    "lifecycle_msgs": "jazzy/distribution.yaml: rcl_interfaces 2.0.4",
    "builtin_interfaces": "jazzy/distribution.yaml: rcl_interfaces 2.0.4",
    "rcl_interfaces": "jazzy/distribution.yaml: rcl_interfaces 2.0.4",
    "rosgraph_msgs": "jazzy/distribution.yaml: rcl_interfaces 2.0.4",
    "tf2_msgs": "jazzy/distribution.yaml: geometry2 0.36.22",
    "tf2_ros_py": "jazzy/distribution.yaml: geometry2 0.36.22 (the Python tf2_ros; tf2_ros is C++)",
    "ament_index_python": "jazzy/distribution.yaml: ament_index 1.8.4",
    "launch": "jazzy/distribution.yaml: launch 3.4.11",
    "launch_ros": "jazzy/distribution.yaml: launch_ros 0.26.12",
    "ros2launch": "jazzy/distribution.yaml: launch_ros 0.26.12",
}
ROSDEP_PYTHON_KEYS = {
    "python3-numpy": "rosdep/python.yaml (ubuntu: python3-numpy)",
    "python3-scipy": "rosdep/python.yaml (ubuntu: python3-scipy)",
    "python3-yaml": "rosdep/python.yaml (ubuntu: python3-yaml)",
    "python3-tqdm": "rosdep/python.yaml (ubuntu: python3-tqdm)",
    "python3-matplotlib": "rosdep/python.yaml (ubuntu: python3-matplotlib)",
    "python3-pytest": "rosdep/python.yaml (ubuntu: python3-pytest)",
    "python3-hypothesis": "rosdep/python.yaml (ubuntu: python3-hypothesis)",
}
PIP_ONLY = {"torch", "open3d-cpu", "transformers", "safetensors", "rosbags", "small_gicp", "tensorboard"}


def _package():
    return parse_package(str(REPO / "package.xml"))


def test_package_xml_is_valid_and_ament_python():
    package = _package()
    package.validate()
    assert package.name == "cvsd_ros"
    assert package.get_build_type() == "ament_python"


def test_every_dependency_is_a_verified_rosdep_key():
    package = _package()
    known = {**JAZZY_ROS_PACKAGES, **ROSDEP_PYTHON_KEYS}
    deps = [d.name for d in package.build_depends + package.buildtool_depends + package.exec_depends
            + package.test_depends + package.build_export_depends + package.doc_depends]
    unknown = sorted(set(deps) - set(known))
    assert not unknown, f"not a verified Jazzy rosdep key: {unknown} (check rosdistro, then list it here)"
    assert not [d for d in deps if d.endswith("-pip")]


def test_the_nodes_ros_imports_are_declared():
    """What cvsd_ros imports from ROS (node, launch file, tools) is an exec_depend."""
    exec_deps = {d.name for d in _package().exec_depends}
    needed = {"rclpy", "sensor_msgs", "geometry_msgs", "nav_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
              "lifecycle_msgs", "builtin_interfaces", "tf2_msgs", "tf2_ros_py", "ament_index_python",
              "launch", "launch_ros", "rmw_fastrtps_cpp"}
    assert needed <= exec_deps, needed - exec_deps


def test_pip_only_libraries_are_pinned_in_requirements_and_named_in_the_readme():
    pins = {}
    for line in (REPO / "requirements.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            pins[name.strip()] = version.strip()
    assert PIP_ONLY <= set(pins), PIP_ONLY - set(pins)
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Install on a ROS 2 Jazzy robot"):]
    section = section[:section.find("\n## ", 3)]
    for name in PIP_ONLY:
        assert name in section, f"{name} is not mentioned in the README's install section"
    assert "rosdep install" in section and "requirements.txt" in section


def _imported_top_level_modules() -> set[str]:
    """Every top-level module the package's code (cvsd_ros, cvsd_model, launch files) imports."""
    import ast

    modules: set[str] = set()
    for path in [*REPO.joinpath("cvsd_ros").glob("*.py"), *REPO.joinpath("cvsd_model").rglob("*.py"),
                 *REPO.joinpath("launch").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                modules.add(node.module.split(".")[0])
    return modules


def _ros_package_of(module: str) -> str | None:
    """The ROS package that provides `module`, from where it is installed: a PyPI ROS wheel
    (distribution ros-*: the package is the module's name) or the ROS build of ../shared/ros
    (.ros/install: the distribution is the colcon package, e.g. tf2_ros_py for tf2_ros);
    None for anything else (the standard library, pip packages, this package)."""
    import importlib.metadata
    import importlib.util

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return None
    distributions = importlib.metadata.packages_distributions().get(module, [])
    if any(name.startswith("ros-") for name in distributions):
        return module
    if str(REPO / ".ros" / "install") in spec.origin:
        return next((name for name in distributions if name != module), module)
    return None


def test_package_xml_declares_every_ros_package_the_code_imports():
    import pytest

    from conftest import _tf2_missing_reason

    if _tf2_missing_reason() is not None:
        pytest.skip("the ROS build of ../shared/ros is not here: tf2_ros / launch cannot be attributed")
    imported = {package for module in _imported_top_level_modules() if (package := _ros_package_of(module))}
    assert {"rclpy", "sensor_msgs", "tf2_ros_py", "launch_ros", "rcl_interfaces", "rosgraph_msgs"} <= imported, imported
    declared = {dep.name for dep in _package().exec_depends}
    assert imported <= declared, f"imported but not in package.xml: {sorted(imported - declared)}"
    assert imported <= set(JAZZY_ROS_PACKAGES), sorted(imported - set(JAZZY_ROS_PACKAGES))
