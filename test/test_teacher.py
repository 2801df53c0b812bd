"""The DINOv2 teacher: interface, frozenness, the real loading path (a local directory), the
patch-token map, and the on-disk feature cache. A tiny random-weight DINOv2 stands in for
ViT-L/14, whose weights cannot be downloaded here."""
import numpy as np
import pytest
import torch

from cvsd_model.teacher.dinov2 import IMAGENET_MEAN, IMAGENET_STD, DinoV2Teacher, TeacherConfig, TeacherError

TINY = {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "patch_size": 14, "image_size": 56}


def images(seed=0, count=2, size=(90, 300)):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(*size, 3), dtype=np.uint8) for _ in range(count)]


def tiny(**kwargs) -> DinoV2Teacher:
    return DinoV2Teacher(TeacherConfig(image_size=(56, 112), random_init=TINY, **kwargs))


def test_feature_map_is_the_final_layer_patch_tokens():
    teacher = tiny()
    imgs = images()
    maps = teacher(imgs)
    assert maps.shape == (2, 32, 4, 8) and maps.dtype == torch.float32
    # Independent path: resize + normalise by hand, run the HF model, drop CLS, reshape.
    pixels = torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255 for i in imgs])
    pixels = torch.nn.functional.interpolate(pixels, size=(56, 112), mode="bilinear", antialias=True)
    pixels = (pixels - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        tokens = teacher.model(pixel_values=pixels).last_hidden_state
    expected = tokens[:, 1:].reshape(2, 4, 8, 32).permute(0, 3, 1, 2)
    assert torch.allclose(maps, expected.half().float(), atol=1e-6)  # stored at cache_dtype float16
    # Token (row 1, col 5) is patch (1, 5): the map is row-major over the 4 x 8 patch grid.
    assert torch.allclose(maps[0, :, 1, 5], tokens[0, 1 + 1 * 8 + 5].half().float())


def test_paper_geometry_gives_a_32_by_64_map():
    teacher = DinoV2Teacher(TeacherConfig(random_init=TINY))  # image_size default 448 x 896
    assert teacher.feature_size == (32, 64)
    assert teacher(images(count=1, size=(40, 120))).shape == (1, 32, 32, 64)


def test_teacher_is_frozen_and_not_a_module():
    teacher = tiny()
    assert not isinstance(teacher, torch.nn.Module)
    assert not teacher.model.training
    assert all(not p.requires_grad for p in teacher.model.parameters())
    out = teacher(images(count=1))
    assert not out.requires_grad


def test_random_init_is_seeded_and_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    a, b, c = tiny(seed=1), tiny(seed=1), tiny(seed=2)
    assert torch.equal(torch.random.get_rng_state(), before)
    assert a.fingerprint == b.fingerprint != c.fingerprint
    imgs = images()
    assert torch.equal(a(imgs), b(imgs)) and not torch.equal(a(imgs), c(imgs))


def test_loads_a_local_directory_through_from_pretrained(tmp_path):
    source = tiny(seed=3)
    source.model.save_pretrained(tmp_path / "dinov2")
    loaded = DinoV2Teacher(TeacherConfig(model=str(tmp_path / "dinov2"), image_size=(56, 112)))
    imgs = images()
    assert torch.equal(loaded(imgs), source(imgs))
    assert loaded.fingerprint == DinoV2Teacher(TeacherConfig(model=str(tmp_path / "dinov2"),
                                                             image_size=(56, 112))).fingerprint


def test_unloadable_model_is_a_clear_error(tmp_path):
    with pytest.raises(TeacherError, match="no such directory"):
        DinoV2Teacher(TeacherConfig(model=str(tmp_path / "missing")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(TeacherError, match="could not load the DINOv2 teacher"):
        DinoV2Teacher(TeacherConfig(model=str(tmp_path / "empty")))


def test_feature_cache_keys_by_image_content_and_teacher(tmp_path):
    teacher = tiny(cache_dir=str(tmp_path))
    imgs = images()
    first = teacher(imgs)
    assert (teacher.cache.hits, teacher.cache.misses) == (0, 2)
    second = teacher(imgs)
    assert (teacher.cache.hits, teacher.cache.misses) == (2, 2)
    assert torch.equal(first, second)
    # A changed pixel is another key; another teacher is another folder.
    changed = [imgs[0].copy()]
    changed[0][0, 0, 0] ^= 1
    teacher(changed)
    assert teacher.cache.misses == 3
    other = tiny(seed=5, cache_dir=str(tmp_path))
    other(imgs)
    assert other.cache.misses == 2 and other.cache.folder != teacher.cache.folder
    # Hit or miss, the same numbers: an uncached teacher rounds to the same storage dtype.
    assert torch.equal(tiny()(imgs), first)
    # A corrupt entry is recomputed, not trusted.
    entry = next(teacher.cache.folder.glob("*.safetensors"))
    entry.write_bytes(b"garbage")
    assert torch.equal(teacher(imgs), first)


def test_bad_image_size_is_refused():
    with pytest.raises(ValueError, match="multiple of the patch size"):
        DinoV2Teacher(TeacherConfig(image_size=(50, 100), random_init=TINY))
