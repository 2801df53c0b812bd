"""`cvsd-viz pca` and cvsd_model.eval.viz: the paper's PCA colouring of Stage-1 distillation.

On a real KITTI object frame (6000-point budget), the tiny random-weight teacher of
config/train/tiny.yaml and a 2-step tiny Stage-1 run: the PNG, the one shared PCA basis (the
colours of every panel are that basis applied to independently computed vectors; a student
whose descriptors equal the projected teacher features gets panel (B)'s colours), and the
command line's errors (exit status 2, one line on stderr).
"""
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from cvsd_model.checkpoint import load_checkpoint, save_checkpoint
from cvsd_model.cli.viz import main
from cvsd_model.datasets import KittiObjectFrames, PointBudget
from cvsd_model.eval.viz import (
    VizError,
    checkpoint_label,
    fit_pca_basis,
    load_projector,
    pca_figure,
    pca_panels,
    save_pca_png,
)
from cvsd_model.network import CvsdNetwork
from cvsd_model.teacher.dinov2 import DinoV2Teacher
from cvsd_model.teacher.lifting import ViewFeatures, lift_features, project_points, visible
from cvsd_model.train.config import load_train_config
from cvsd_model.train.stage1 import PROJECTOR_FILE, Stage1Task
from cvsd_model.train.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]
STAGE1 = REPO / "config" / "train" / "stage1.yaml"
TINY = REPO / "config" / "train" / "tiny.yaml"
MAX_POINTS = 6000


def normalised(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.fixture(scope="session")
def kitti_root(shared_data) -> Path:
    return shared_data / "kitti_object" / "training"


@pytest.fixture(scope="session")
def frame(kitti_root):
    return KittiObjectFrames(kitti_root, budget=PointBudget(MAX_POINTS))[0]


@pytest.fixture(scope="session")
def config():
    return load_train_config(STAGE1, TINY, steps=2, checkpoint_every=2)


@pytest.fixture(scope="session")
def teacher(config):
    return DinoV2Teacher(config.teacher.build("cpu"))


@pytest.fixture(scope="session")
def stage1_checkpoint(tmp_path_factory, config, frame, teacher) -> Path:
    """A 2-step tiny Stage-1 run on the frame: its checkpoint directory."""
    run = tmp_path_factory.mktemp("stage1_run")
    task = Stage1Task(config, frames=[frame], teacher=teacher, data_labels=["kitti_object:test"])
    Trainer(config, task, run, progress=False).fit()
    checkpoint = run / "checkpoints" / "step_0000002"
    assert (checkpoint / PROJECTOR_FILE).is_file()
    return checkpoint


@pytest.fixture(scope="session")
def student(stage1_checkpoint):
    network, info = load_checkpoint(stage1_checkpoint)
    return network, info, load_projector(stage1_checkpoint)


class EchoStudent(torch.nn.Module):
    """A 'student' whose descriptors are the normalised projected teacher features z = W f at
    every lifted point (random unit vectors elsewhere)."""

    def __init__(self, frame, teacher, weight):
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(1))
        maps = teacher([c.image for c in frame.cameras])
        lifted = lift_features(torch.from_numpy(frame.points[:, :3]), [
            ViewFeatures(maps[v], c.intrinsics, c.T_cam_lidar, c.image_size) for v, c in enumerate(frame.cameras)])
        generator = torch.Generator().manual_seed(5)
        out = torch.randn(frame.points.shape[0], weight.shape[0], generator=generator)
        out[lifted.index] = lifted.features @ weight.T
        self.descriptors = torch.nn.functional.normalize(out, dim=1)

    def forward(self, points):
        return SimpleNamespace(point_descriptors=lambda: self.descriptors)


# ---------------------------------------------------------------------------- the basis


def test_fit_pca_basis_is_orthonormal_deterministic_and_scales_to_unit_range():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 16)) * np.linspace(3, 0.1, 16)
    basis = fit_pca_basis(x, clip_percentile=0.0)
    assert np.allclose(basis.components @ basis.components.T, np.eye(3), atol=1e-10)
    colors = basis.colors(x)
    assert colors.min() == 0.0 and colors.max() == 1.0
    assert np.allclose(colors.min(axis=0), 0) and np.allclose(colors.max(axis=0), 1)  # min/max per channel
    again = fit_pca_basis(x[rng.permutation(500)], clip_percentile=0.0)
    assert np.allclose(again.components, basis.components) and np.allclose(again.colors(x), colors)
    # Only directions matter: scaling a vector does not change its colour.
    assert np.allclose(basis.colors(x * 7.5), colors)
    clipped = fit_pca_basis(x, clip_percentile=5.0).colors(x)
    assert clipped.min() == 0.0 and clipped.max() == 1.0 and ((clipped == 1.0).mean(axis=0) > 0.03).all()


# ---------------------------------------------------------------------------- panels and PNG


def test_png_is_written_with_the_expected_size(tmp_path, frame, teacher, student):
    network, info, projector = student
    random_network = CvsdNetwork(info.network).eval()
    figure = pca_figure(frame, teacher, network, projector.weight, camera=0, random_network=random_network,
                        student_label=checkpoint_label(info), dpi=100)
    titles = [ax.get_title() for ax in figure.axes]
    assert titles[0].startswith("(A)") and "TEST TEACHER" in titles[0]
    assert titles[1].startswith("(B)") and titles[2].startswith("(C)") and titles[3].startswith("(D)")
    assert "stage1, 2 steps" in titles[3]
    assert "RANDOM-INIT TEST TEACHER" in figure._suptitle.get_text()
    assert teacher.label in figure._suptitle.get_text()

    out = tmp_path / "sub" / "pca.png"
    panels = save_pca_png(out, frame, teacher, network, projector.weight, camera=0,
                          random_network=random_network, student_label=checkpoint_label(info), dpi=100)
    with Image.open(out) as image:
        image.verify()
    with Image.open(out) as image:
        assert image.format == "PNG"
        width, height = image.size
        pixels = np.asarray(image.convert("RGB"))
    w_in, h_in = figure.get_size_inches()
    assert abs(width - w_in * 100) <= 1 and abs(height - h_in * 100) <= 1
    assert width > height  # 2 x 2 panels of a 1242 x 375 KITTI image
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 500  # not a blank canvas
    assert len(panels.point_index) > 500


def test_one_basis_colours_every_panel(frame, teacher, student):
    """(A) and (B) are the returned basis applied to the teacher map / lifted features computed
    here independently, and the drawn scatter colours are those colours."""
    network, info, projector = student
    W = projector.weight
    figure = pca_figure(frame, teacher, network, W, camera=0)
    panels = figure.pca_panels

    camera = frame.cameras[0]
    xyz = torch.from_numpy(frame.points[:, :3])
    uv, depth = project_points(xyz, camera.T_cam_lidar, camera.intrinsics)
    expected_index = np.nonzero(visible(uv, depth, camera.image_size).numpy())[0]
    assert np.array_equal(np.sort(panels.point_index), expected_index)
    assert np.all(np.diff(panels.depth) <= 0)  # drawn far to near
    assert np.allclose(panels.uv, uv[panels.point_index].numpy(), atol=1e-4)

    maps = teacher([camera.image])
    lifted = lift_features(xyz, [ViewFeatures(maps[0], camera.intrinsics, camera.T_cam_lidar, camera.image_size)])
    row = {int(i): k for k, i in enumerate(lifted.index)}
    z = lifted.features[[row[int(i)] for i in panels.point_index]] @ W.T
    assert np.allclose(panels.teacher_vectors, normalised(z), atol=1e-6)
    # The basis is fitted on exactly these vectors (centred at their mean) ...
    refit = fit_pca_basis(z)
    assert np.allclose(refit.mean, panels.basis.mean) and np.allclose(refit.components, panels.basis.components)
    # ... and (B) is that basis applied to them.
    assert np.allclose(panels.teacher_colors, panels.basis.colors(z), atol=1e-6)
    # (A): every patch of the map projected with W_proj, through the same basis.
    C, h, w = maps[0].shape
    cells = (maps[0].reshape(C, h * w).T @ W.T).numpy()
    assert np.allclose(panels.map_colors, panels.basis.colors(cells).reshape(h, w, 3), atol=1e-6)
    # (D): the student's normalised descriptors at the same points, same basis.
    with torch.no_grad():
        descriptors = network(torch.from_numpy(frame.points)).point_descriptors()
    assert np.allclose(panels.student_colors, panels.basis.colors(descriptors[panels.point_index]), atol=1e-5)
    # What is drawn is what was computed.
    drawn_b = figure.axes[1].collections[0].get_facecolors()[:, :3]
    drawn_d = figure.axes[2].collections[0].get_facecolors()[:, :3]
    assert np.allclose(drawn_b, panels.teacher_colors) and np.allclose(drawn_d, panels.student_colors)
    assert np.allclose(figure.axes[0].images[1].get_array(), panels.map_colors)


def test_a_student_equal_to_the_projected_teacher_gets_the_colours_of_b(frame, teacher, student):
    _, info, projector = student
    echo = EchoStudent(frame, teacher, projector.weight)
    random_network = CvsdNetwork(info.network).eval()
    panels = pca_panels(frame, teacher, echo, projector.weight, camera=0, random_network=random_network)
    assert np.allclose(panels.student_colors, panels.teacher_colors, atol=1e-5)
    assert np.allclose(panels.student_vectors, panels.teacher_vectors, atol=1e-5)
    # The colours vary over the frame (a constant colouring would pass the test above trivially) and
    # a random-init student's do not match them.
    assert panels.teacher_colors.std(axis=0).min() > 0.05
    assert not np.allclose(panels.random_colors, panels.teacher_colors, atol=0.05)


def test_mismatched_inputs_are_refused(frame, teacher, student):
    network, _, projector = student
    with pytest.raises(VizError, match="teacher gives 64-d"):
        pca_panels(frame, teacher, network, torch.zeros(projector.weight.shape[0], 65))
    with pytest.raises(VizError, match="student's descriptors"):
        pca_panels(frame, teacher, network, torch.zeros(projector.weight.shape[0] + 1, 64))
    with pytest.raises(VizError, match="has no camera"):
        pca_panels(replace(frame, cameras=()), teacher, network, projector.weight)
    with pytest.raises(VizError, match="out of range"):
        pca_panels(frame, teacher, network, projector.weight, camera=3)
    with pytest.raises(VizError, match="no camera 'CAM_FRONT'"):
        pca_panels(frame, teacher, network, projector.weight, camera="CAM_FRONT")


# ---------------------------------------------------------------------------- command line


def cli(*args):
    return main(["pca", *map(str, args)])


def test_cli_writes_the_png(tmp_path, capsys, kitti_root, stage1_checkpoint):
    out = tmp_path / "pca.png"
    rc = cli("--checkpoint", stage1_checkpoint, "--frame-dataset", "kitti_object",
             "--frame-arg", f"root={kitti_root}", "--index", 0, "--camera", "image_2",
             "--teacher-config", TINY, "--max-points", MAX_POINTS, "--random-baseline", "--device", "cpu",
             "--dpi", 60, "--out", out)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "wrote" in captured.out and "camera image_2" in captured.out
    assert "warning" not in captured.err  # the projector's teacher fingerprint is the tiny teacher's
    with Image.open(out) as image:
        image.verify()
    with Image.open(out) as image:
        assert image.format == "PNG" and image.size[0] > image.size[1] > 200


@pytest.fixture
def error_args(tmp_path, kitti_root):
    return ["--frame-dataset", "kitti_object", "--frame-arg", f"root={kitti_root}", "--teacher-config", TINY,
            "--max-points", MAX_POINTS, "--device", "cpu", "--out", tmp_path / "never.png"]


def expect_error(capsys, args, match):
    rc = cli(*args)
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cvsd-viz: error: "), err
    assert match in lines[0], lines[0]


def test_cli_errors_exit_2(tmp_path, capsys, monkeypatch, stage1_checkpoint, error_args, kitti_root):
    expect_error(capsys, ["--checkpoint", tmp_path / "missing", *error_args], "no checkpoint at")

    init = save_checkpoint(CvsdNetwork(load_checkpoint(stage1_checkpoint)[1].network), tmp_path / "init",
                           stage="init")
    expect_error(capsys, ["--checkpoint", init, *error_args], f"no {PROJECTOR_FILE}")

    other = tmp_path / "other_teacher.yaml"
    other.write_text("teacher:\n  random_init: {hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, "
                     "patch_size: 14, image_size: 224}\n")
    expect_error(capsys, ["--checkpoint", stage1_checkpoint, *error_args, "--teacher-config", other],
                 "takes 64-d teacher features")

    # A frame without cameras, from a dataset registered for this test only.
    import cvsd_model.datasets as datasets

    class NoCameras:
        def __init__(self, **kwargs):
            self.inner = KittiObjectFrames(kitti_root, budget=PointBudget(MAX_POINTS))

        def __getitem__(self, index):
            return replace(self.inner[index], cameras=())

    monkeypatch.setitem(datasets._DATASETS, "viz_test_no_cameras", NoCameras)
    args = list(error_args)
    args[args.index("kitti_object")] = "viz_test_no_cameras"
    expect_error(capsys, ["--checkpoint", stage1_checkpoint, *args], "has no camera")

    expect_error(capsys, ["--checkpoint", stage1_checkpoint, *error_args, "--index", 9], "out of range")
    expect_error(capsys, ["--checkpoint", stage1_checkpoint, *error_args, "--frame-arg", "colour=red"],
                 "unexpected keyword")
    assert not (tmp_path / "never.png").exists()


def test_entry_point_exit_status(tmp_path):
    """The real process: exit status 2 and one stderr line (here: a missing checkpoint)."""
    proc = subprocess.run([sys.executable, "-m", "cvsd_model.cli.viz", "pca", "--checkpoint", str(tmp_path / "x"),
                           "--frame-dataset", "kitti_object", "--out", str(tmp_path / "x.png")],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and "no checkpoint at" in proc.stderr


def test_cli_warns_when_the_teacher_is_not_the_projectors(tmp_path, capsys, kitti_root, stage1_checkpoint):
    other_seed = tmp_path / "seed1.yaml"
    other_seed.write_text("teacher:\n  seed: 1\n")
    out = tmp_path / "pca.png"
    rc = cli("--checkpoint", stage1_checkpoint, "--frame-dataset", "kitti_object", "--frame-arg", f"root={kitti_root}",
             "--teacher-config", TINY, "--teacher-config", other_seed, "--max-points", 2000, "--device", "cpu",
             "--dpi", 40, "--out", out)
    captured = capsys.readouterr()
    assert rc == 0 and out.is_file()
    assert captured.err.count("cvsd-viz: warning: the projector was trained with teacher") == 1


def test_training_curves_average_the_logged_terms_and_draw_a_png(tmp_path):
    from cvsd_model.eval.plots import moving_average, training_curves_png

    run = tmp_path / "run"
    run.mkdir()
    rows = ["step,lr,seconds,total,pose"] + [f"{10 * i},0.001,1.0,{i},{'' if i == 2 else 2 * i}" for i in range(1, 6)]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    # Trailing mean over 2 rows, by hand: total 1, 1.5, 2.5, 3.5, 4.5; pose skips its empty cell.
    assert np.allclose(moving_average(np.array([1.0, 2, 3, 4, 5]), 2), [1, 1.5, 2.5, 3.5, 4.5])
    assert np.allclose(moving_average(np.array([2.0, np.nan, 6, 8, 10]), 2), [2, 2, 6, 7, 9])
    last = training_curves_png(run, tmp_path / "curves.png", window=2)
    assert last == {"total": 4.5, "pose": 9.0}   # lr and seconds are bookkeeping, not plotted
    assert (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cvsd_viz_curves_refuses_a_directory_without_metrics(tmp_path, capsys):
    from cvsd_model.cli.viz import main

    assert main(["curves", str(tmp_path), "--out", str(tmp_path / "c.png")]) == 2
    assert "no metrics.csv" in capsys.readouterr().err


def test_training_curves_refuse_a_run_that_logs_no_term(tmp_path):
    from cvsd_model.eval.plots import training_curves_png

    (tmp_path / "metrics.csv").write_text("step,lr,lr_backbone,seconds\n10,0.1,0.01,1.0\n")
    with pytest.raises(ValueError, match="no term to plot"):
        training_curves_png(tmp_path, tmp_path / "c.png")
