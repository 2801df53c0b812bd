"""The test-time DINOv2 projection ablation (dinov2-projection) on real KITTI object frames.

With a tiny random-weight teacher the features mean nothing across images, but a frame and the
same frame moved by a known rigid offset (its camera moved with it) see the same pixels at the
same points, so lifted features agree and the shared pose pipeline must find the offset; two
different frames must not register. The paper's 100-pair KITTI odometry diagnostic needs the
odometry images, which ../shared/data does not hold."""
import math

import numpy as np
import pytest

from cvsd_model.datasets.pairs import PairRecord
from cvsd_model.eval.benchmark import PairLoader, kitti_camera_lookup, run_benchmark
from cvsd_model.eval.methods import lifted_descriptors, make_method

TINY = {"hidden_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2, "patch_size": 14,
        "image_size": 224}


@pytest.fixture(scope="module")
def method():
    pytest.importorskip("transformers")
    from cvsd_model.teacher.dinov2 import TeacherConfig

    teacher = TeacherConfig(image_size=(112, 224), random_init=TINY)
    return make_method("dinov2-projection", teacher=teacher,
                       overrides={"device": "cpu", "ransac.num_hypotheses": 5000})


@pytest.fixture(scope="module")
def frames(shared_data):
    from cvsd_model.datasets import KittiObjectFrames

    root = shared_data / "kitti_object"
    return root, KittiObjectFrames(root)


def _offset(yaw_deg, t):
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


def test_lifted_descriptors_come_from_the_cameras(method, frames):
    root, dataset = frames
    frame = dataset[0]
    desc = lifted_descriptors(frame, method.teacher, 512, 0.3)
    assert method.needs_cameras and "DINOv2 projection" in method.label
    assert desc.features.shape == (len(desc), 64)  # the teacher's width, not the student's
    np.testing.assert_allclose(desc.features.norm(dim=1).numpy(), 1.0, atol=1e-5)
    # every superpoint is a point a camera sees: in front of it (depth > 0.5 m)
    camera = frame.cameras[0]
    xyz = desc.points.numpy().astype(np.float64)
    depth = xyz @ camera.T_cam_lidar[:3, :3].T[:, 2] + camera.T_cam_lidar[2, 3]
    assert (depth >= 0.5).all()
    bare = type(frame)(frame.name, frame.points, (), frame.sensor)
    with pytest.raises(ValueError, match="camera"):
        lifted_descriptors(bare, method.teacher, 512, 0.3)


def test_dinov2_projection_through_the_shared_pipeline(method, frames, tmp_path):
    root, dataset = frames
    offset = _offset(25.0, (3.0, -1.5, 0.0))
    same = PairRecord("training/velodyne/000001.bin", "training/velodyne/000001.bin",
                      np.linalg.inv(offset), "kitti/velodyne", "object",
                      {"source_offset": offset.tolist()})
    different = PairRecord("training/velodyne/000000.bin", "training/velodyne/000002.bin",
                           np.eye(4), "kitti/velodyne", "object", {"negative": True})
    loader = PairLoader(root, cameras=kitti_camera_lookup(dataset))
    source, _ = loader(same)
    # the loader moved the camera with the cloud: the moved points project where they did
    raw = dataset[1]
    assert source.cameras[0].T_cam_lidar == pytest.approx(
        raw.cameras[0].T_cam_lidar @ np.linalg.inv(offset))
    results = run_benchmark([same, different], method, tmp_path / "dino.jsonl", loader=loader,
                            progress=False, warm_up=False)
    ok, wrong = results
    assert ok.error == "" and ok.success["1m/2deg"], (ok.rte_m, ok.rre_deg)
    assert wrong.negative and wrong.score < ok.score
