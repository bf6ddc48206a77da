"""Training data: random warps, the photometric change, pair datasets with exact ground truth, the data module."""

from __future__ import annotations

import math
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import BUNDLED, shared_path
from PIL import Image

from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.training.datamodule import AlignmentDataModule, split_scenes
from kornia_lk.training.datasets import SyntheticPairs, TimeLapsePairs, image_files
from kornia_lk.training.pairs import cut_pair, source_size
from kornia_lk.training.photometric import Photometric
from kornia_lk.training.warps import crop_intrinsics, random_homography, random_rotation

SIZE = (32, 48)
KEYS = {"template", "reference", "matrix", "K", "valid", "scene"}


# -- helpers --------------------------------------------------------------------------------------------------------
def coordinates(height: int, width: int) -> torch.Tensor:
    """A ``(3, H, W)`` image whose channels are its own pixel coordinates ``x / (W - 1)``, ``y / (H - 1)``, 0.5."""
    ys, xs = torch.meshgrid(torch.arange(float(height)), torch.arange(float(width)), indexing="ij")
    return torch.stack([xs / (width - 1), ys / (height - 1), torch.full_like(xs, 0.5)])


def bilinear(image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(C, N)`` values of a ``(C, H, W)`` image at ``(N, 2)`` pixel points (centres at integers), float64."""
    height, width = image.shape[-2:]
    grid = torch.stack([2 * points[:, 0] / (width - 1) - 1, 2 * points[:, 1] / (height - 1) - 1], dim=-1)
    return F.grid_sample(image[None].double(), grid[None, None].double(), align_corners=True)[0, :, 0]


def inside(points: torch.Tensor, height: int, width: int) -> torch.Tensor:
    return (points >= 0).all(-1) & (points[:, 0] <= width - 1) & (points[:, 1] <= height - 1)


def pixels(count: int, height: int, width: int, seed: int) -> torch.Tensor:
    """``count`` random integer pixel positions of a ``(height, width)`` image, float64."""
    generator = torch.Generator().manual_seed(seed)
    return (
        torch.rand(count, 2, generator=generator, dtype=torch.float64) * torch.tensor([width - 1, height - 1])
    ).round()


def truth_errors(sample: dict, source_shape: tuple[int, int], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Largest disagreement, in source pixels, of the source coordinates the template and the reference hold for
    the same point through ``M``: ``(backward, forward)``.

    backward: reference pixels ``x_r`` against the template sampled at ``M^-1 x_r`` (exact: the template is an
    integer crop of the source); forward: template pixels ``x`` against the reference sampled at ``M x`` (bilinear
    interpolation of the reference, exact up to the warp's curvature over one pixel).
    """
    height, width = sample["template"].shape[-2:]
    scale = torch.tensor([source_shape[1] - 1.0, source_shape[0] - 1.0], dtype=torch.float64)[:, None]
    matrix = sample["matrix"].double()
    template, reference, valid = sample["template"], sample["reference"], sample["valid"]
    x_r = pixels(400, height, width, seed)
    x_t = apply_matrix(torch.linalg.inv(matrix), x_r)
    keep = inside(x_t, height, width) & (bilinear(valid, x_r)[0] == 1)
    backward = ((bilinear(template, x_t) - bilinear(reference, x_r))[:2] * scale).abs()[:, keep]
    x_t = pixels(400, height, width, seed + 1)
    x_r = apply_matrix(matrix, x_t)
    keep = inside(x_r, height, width)
    keep[keep.clone()] = bilinear(valid, x_r[keep])[0] == 1  # all four neighbours valid
    forward = ((bilinear(template, x_t) - bilinear(reference, x_r))[:2] * scale).abs()[:, keep]
    assert backward.shape[1] > 100 and forward.shape[1] > 100
    return backward.max(), forward.max()


def exact_source(size: tuple[int, int], warp: str, magnitude: tuple[float, float]) -> tuple[int, int]:
    """A source shape the datasets use as it is (no resizing): just the crop plus the warp's reach."""
    reach = SyntheticPairs(torch.zeros(3, 2, 2), size=size, warp=warp, magnitude=magnitude, photometric=None).reach
    return size[0] + 2 * reach, size[1] + 2 * reach + 7


def save_png(path: Path, height: int, width: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8)).save(path)
    return path


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small images: one thread is faster (and steadier on a loaded machine) than several."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``images_a`` (3 images), ``images_b`` (2), scenes ``scene1`` (3 frames), ``scene2``, ``scene3`` (2)."""
    root = tmp_path_factory.mktemp("training")
    for name, count in (("images_a", 3), ("images_b", 2), ("scene1", 3), ("scene2", 2), ("scene3", 2)):
        for index in range(count):
            save_png(root / name / f"{index:02d}.png", 40, 60, seed=hash((name, index)) % 1000)
    return root


# -- warps ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shift", [0.0, 0.5, 3.0, 16.0])
def test_random_homography_mean_corner_shift_is_exact(shift: float) -> None:
    for seed in range(5):
        matrix = random_homography(*SIZE, shift, torch.Generator().manual_seed(seed))
        assert matrix.dtype == torch.float64 and matrix.shape == (3, 3)
        error = corner_error(matrix[None], torch.eye(3, dtype=torch.float64), *SIZE)
        assert float(error) == pytest.approx(shift, abs=1e-9)
        assert torch.equal(matrix, random_homography(*SIZE, shift, torch.Generator().manual_seed(seed)))
    assert not torch.equal(matrix, random_homography(*SIZE, shift + 1, torch.Generator().manual_seed(0)))


def test_random_rotation_is_a_rotation_by_the_angle() -> None:
    K = crop_intrinsics(*SIZE, 60.0, like=torch.zeros((), dtype=torch.float64))
    axes = []
    for seed, angle in enumerate([0.0, 0.01, 0.1, 0.25, 1.0] * 40):
        matrix = random_rotation(K, angle, torch.Generator().manual_seed(seed))
        rotation = torch.linalg.inv(K) @ matrix @ K
        assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
        assert float(torch.det(rotation)) == pytest.approx(1.0, abs=1e-12)
        cos = float(((rotation.trace() - 1) / 2).clamp(-1, 1))
        assert math.acos(cos) == pytest.approx(angle, abs=1e-6)
        if angle > 0.05:
            skew = (rotation - rotation.T) / 2
            axes.append(torch.stack([skew[2, 1], skew[0, 2], skew[1, 0]]) / math.sin(angle))
    axes = torch.stack(axes)
    assert torch.allclose(axes.norm(dim=-1), torch.ones(len(axes), dtype=torch.float64), atol=1e-9)
    assert axes.mean(0).abs().max() < 0.2  # no preferred direction
    assert axes.abs().mean(0).min() > 0.3  # every component drawn (uniform: 0.5)
    assert random_rotation(K.float(), 0.1, torch.Generator()).dtype == torch.float32


def test_crop_intrinsics() -> None:
    K = crop_intrinsics(32, 48, 90.0, like=torch.zeros((), dtype=torch.float64))
    assert K.dtype == torch.float64
    expected = torch.tensor([[24.0, 0.0, 23.5], [0.0, 24.0, 15.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(K, expected, atol=1e-12)
    with pytest.raises(ValueError, match="fov"):
        crop_intrinsics(32, 48, 180.0)


# -- exact ground truth ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("warp", "magnitude", "source"),
    [
        ("homography", (2.0, 12.0), (50, 80)),
        ("rotation", (0.0, 0.3), (205, 600)),
        ("homography", (4.0, 4.0), (30, 250)),
    ],
)
def test_synthetic_pairs_exact_truth_on_resized_sources(warp: str, magnitude: tuple, source: tuple) -> None:
    """The source is resized (down, or up for a thin panorama); template x and reference M x see one point."""
    pairs = SyntheticPairs(coordinates(*source), size=SIZE, warp=warp, magnitude=magnitude, photometric=None)
    for index in range(0, 16, 3):
        sample = pairs[index]
        resized = pairs._cache[0].shape[-2:]
        assert tuple(resized) == source_size(*source, SIZE, pairs.reach)
        backward, _ = truth_errors(sample, source, seed=index)
        assert backward < 1e-3
        assert sample["valid"].mean() > 0.95
        if warp == "homography":
            assert float(corner_error(sample["matrix"][None], torch.eye(3), *SIZE)) >= magnitude[0] - 1e-4


@pytest.mark.parametrize(("warp", "magnitude"), [("homography", (1.5, 1.5)), ("rotation", (0.05, 0.05))])
def test_synthetic_pairs_exact_truth_forward(warp: str, magnitude: tuple) -> None:
    """Template pixels x against the reference sampled at M x, to < 1e-3 px (a warp mild enough for bilinear
    sampling of the reference to be exact at that tolerance), and the drawn magnitude is exact."""
    size = (64, 96)
    source = exact_source(size, warp, magnitude)
    pairs = SyntheticPairs(coordinates(*source), size=size, warp=warp, magnitude=magnitude, photometric=None)
    K = pairs[0]["K"].double()
    for index in range(4):
        sample = pairs[index]
        assert pairs._cache[0].shape[-2:] == source  # used as it is
        backward, forward = truth_errors(sample, source, seed=index)
        assert backward < 1e-3 and forward < 1e-3
        matrix = sample["matrix"].double()
        if warp == "homography":
            assert float(corner_error(matrix[None], torch.eye(3, dtype=torch.float64), *size)) == pytest.approx(1.5)
        else:
            rotation = torch.linalg.inv(K) @ matrix @ K
            assert torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5)
            assert math.acos(float((rotation.trace() - 1) / 2)) == pytest.approx(0.05, abs=1e-4)


def write_ramp_scene(folder: Path, shape: tuple[int, int], axis: int, frames: int = 3) -> None:
    """Float TIFF frames of one 'camera': frame k holds ``0.5 * coordinate + 0.1 k`` along ``axis``."""
    folder.mkdir(parents=True)
    ramp = coordinates(*shape)[axis].numpy().astype(np.float32)
    for k in range(frames):
        Image.fromarray(0.5 * ramp + 0.1 * k, mode="F").save(folder / f"frame{k}.tif")


@pytest.mark.parametrize(("warp", "magnitude"), [("homography", (1.5, 1.5)), ("rotation", (0.05, 0.05))])
def test_timelapse_pairs_exact_truth(tmp_path: Path, warp: str, magnitude: tuple) -> None:
    """Two different frames, one crop: the reference at M x holds the template's coordinate (up to the frames'
    brightness offset), along x in one scene and y in the other."""
    size = (64, 96)
    source = exact_source(size, warp, magnitude)
    write_ramp_scene(tmp_path / "along_x", source, axis=0)
    write_ramp_scene(tmp_path / "along_y", source, axis=1)
    pairs = TimeLapsePairs(
        [tmp_path / "along_x", tmp_path / "along_y"], size=size, warp=warp, magnitude=magnitude, pairs_per_scene=3
    )
    assert len(pairs) == 6
    for index in range(6):
        sample = pairs[index]
        axis = index // 3
        assert sample["scene"] == ("along_x", "along_y")[axis]
        scale = (source[1] - 1.0, source[0] - 1.0)[axis] / 0.5
        x_t = pixels(300, *size, seed=index)
        x_r = apply_matrix(sample["matrix"].double(), x_t)
        keep = inside(x_r, *size)
        difference = (bilinear(sample["reference"], x_r[keep]) - bilinear(sample["template"], x_t[keep]))[0]
        offset = float(difference.median())
        assert round(offset / 0.1) != 0 and abs(offset - round(offset / 0.1) * 0.1) < 1e-5  # two different frames
        assert ((difference - offset).abs().max() * scale) < 1e-3


def test_cut_pair_valid_mask_and_zeros_outside() -> None:
    source = torch.rand(3, *SIZE) * 0.5 + 0.5
    shift = torch.tensor([[1.0, 0.0, 5.0], [0.0, 1.0, -3.0], [0.0, 0.0, 1.0]])
    pair = cut_pair(source, source, shift, SIZE, torch.Generator().manual_seed(0))
    expected = torch.zeros(1, *SIZE)
    expected[:, : SIZE[0] - 3, 5:] = 1
    assert torch.equal(pair["valid"], expected)
    assert torch.equal(pair["reference"] * (1 - expected), torch.zeros(3, *SIZE))
    assert torch.allclose(pair["reference"][:, : SIZE[0] - 3, 5:], source[:, 3:, :-5], atol=1e-5)
    assert torch.equal(pair["template"], source)


# -- reproducibility ------------------------------------------------------------------------------------------------
def test_items_are_pure_functions_of_seed_and_index() -> None:
    image = torch.rand(3, 50, 70, generator=torch.Generator().manual_seed(0))
    make = lambda seed: SyntheticPairs(image, size=SIZE, pairs_per_image=8, seed=seed)  # noqa: E731
    state = torch.get_rng_state()
    first = make(0)
    in_order = [first[i] for i in range(8)]
    assert torch.equal(torch.get_rng_state(), state)  # the global generator is untouched
    again = make(0)
    for i in (5, 2, 7, 0):  # another order, another instance
        for key in KEYS - {"scene"}:
            assert torch.equal(again[i][key], in_order[i][key]), key
    other = make(1)
    assert not torch.equal(other[3]["matrix"], in_order[3]["matrix"])
    assert not torch.equal(other[3]["reference"], in_order[3]["reference"])
    assert not torch.equal(in_order[3]["matrix"], in_order[4]["matrix"])
    torch.manual_seed(123)  # the global seed does not matter
    assert torch.equal(make(0)[6]["reference"], in_order[6]["reference"])


def test_photometric_changes_lighting_within_unit_range() -> None:
    images = torch.rand(4, 3, *SIZE, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    changed = Photometric()(images)
    assert changed.shape == images.shape and changed.dtype == images.dtype
    assert changed.min() >= 0 and changed.max() <= 1
    assert (changed - images).abs().mean() > 0.02
    strong = Photometric(strength=2.0, p_color=1.0, p_gamma=1.0)(images)
    assert strong.min() >= 0 and strong.max() <= 1 and not torch.equal(strong, images)
    off = dict.fromkeys(["p_color", "p_gamma", "p_illumination", "p_shadow", "p_blur", "p_motion_blur", "p_noise"], 0.0)
    assert torch.equal(Photometric(**off)(images), images)
    with pytest.raises(ValueError, match="strength"):
        Photometric(strength=-1.0)
    with pytest.raises(ValueError, match="p_noise"):
        Photometric(p_noise=1.5)
    with pytest.raises(ValueError, match="images"):
        Photometric()(images[:, :1])


# -- real images and files ------------------------------------------------------------------------------------------
def test_image_files(tmp_path: Path) -> None:
    for name in ("b.PNG", "a.jpg", "c.tif", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "sub.png").mkdir()
    assert [p.name for p in image_files(tmp_path)] == ["a.jpg", "b.PNG", "c.tif"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty"):
        image_files(tmp_path / "empty")
    with pytest.raises(ValueError, match="missing"):
        image_files(tmp_path / "missing")


def test_pairs_of_bundled_images(tmp_path: Path) -> None:
    files = image_files(BUNDLED)
    assert len(files) == 6
    pairs = SyntheticPairs([BUNDLED / "graf1.jpg", BUNDLED], size=SIZE, pairs_per_image=1)
    assert len(pairs) == 7 and pairs.sources[0][0] == "graf1" and pairs.sources[1][0] == "data"
    sample = pairs[3]
    assert sample["template"].shape == sample["reference"].shape == (3, *SIZE)
    assert sample["valid"].shape == (1, *SIZE) and sample["matrix"].dtype == torch.float32
    assert 0 <= sample["reference"].min() and sample["reference"].max() <= 1
    scene = tmp_path / "courbevoie"
    scene.mkdir()
    for file in files:
        if file.name.startswith("webcam"):
            shutil.copy(file, scene)
    lapse = TimeLapsePairs([scene], size=SIZE, pairs_per_scene=2)
    sample = lapse[1]
    assert set(sample) == KEYS and sample["scene"] == "courbevoie"
    assert not torch.allclose(sample["template"], sample["reference"], atol=0.05)  # day and night


def test_panorama_scene_is_upscaled() -> None:
    folder = shared_path("webcam", "panorama")
    pairs = TimeLapsePairs([folder], size=(64, 64), pairs_per_scene=1)
    sample = pairs[0]
    assert sample["template"].shape == (3, 64, 64)
    assert min(next(iter(pairs._cache.values())).shape[-2:]) >= 64 + 2 * pairs.reach


# -- arguments ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("arguments", "name"),
    [
        ({"size": (1, 48)}, "size"),
        ({"size": (32,)}, "size"),
        ({"size": (32.0, 48)}, "size"),
        ({"magnitude": (3.0, 1.0)}, "magnitude"),
        ({"magnitude": (-1.0, 2.0)}, "magnitude"),
        ({"magnitude": (1.0, "a")}, "magnitude"),
        ({"warp": "rotation", "magnitude": (0.0, 4.0)}, "magnitude"),
        ({"warp": "affine"}, "warp"),
        ({"pairs_per_image": 0}, "pairs_per_image"),
        ({"photometric": "strong"}, "photometric"),
        ({"fov": 0.0}, "fov"),
        ({"seed": -1}, "seed"),
        ({"images": []}, "images"),
        ({"images": torch.rand(2, 8, 8)}, "images"),
        ({"images": torch.rand(3, 8, 8) * 3}, "images"),
        ({"images": "/nonexistent/folder"}, "images"),
    ],
)
def test_synthetic_pairs_refuse_bad_arguments(arguments: dict, name: str) -> None:
    arguments = {"images": torch.rand(3, 8, 8), **arguments}
    with pytest.raises(ValueError, match=name):
        SyntheticPairs(**arguments)


def test_timelapse_pairs_refuse_bad_arguments(folders: Path, tmp_path: Path) -> None:
    save_png(tmp_path / "lonely" / "0.png", 20, 20, 0)
    with pytest.raises(ValueError, match=r"lonely.*at least 2"):
        TimeLapsePairs([tmp_path / "lonely"])
    with pytest.raises(ValueError, match="missing"):
        TimeLapsePairs([tmp_path / "missing"])
    with pytest.raises(ValueError, match="scenes"):
        TimeLapsePairs([])
    with pytest.raises(ValueError, match="pairs_per_scene"):
        TimeLapsePairs([folders / "scene1"], pairs_per_scene=0)


# -- data module ----------------------------------------------------------------------------------------------------
def test_split_scenes_covers_all_without_overlap() -> None:
    folders = [f"scene{i}" for i in range(10)]
    train, val = split_scenes(folders, val_fraction=0.3, seed=4)
    assert len(val) == 3 and not set(train) & set(val) and sorted(train + val) == sorted(folders)
    assert (train, val) == split_scenes(folders, val_fraction=0.3, seed=4)
    assert split_scenes(folders[:2], 0.1)[1] and split_scenes(folders, 0.0) == (folders, [])
    with pytest.raises(ValueError, match="val_fraction"):
        split_scenes(folders, 1.0)


def test_datamodule_refuses_overlap_and_bad_arguments(folders: Path) -> None:
    a, s1, s2 = str(folders / "images_a"), str(folders / "scene1"), str(folders / "scene2")
    with pytest.raises(ValueError, match=r"train_images and val_images share .*images_a"):
        AlignmentDataModule(train_images=(a,), val_images=(str(folders / "images_a" / "01.png"),))
    with pytest.raises(ValueError, match=r"train_timelapse and val_timelapse share .*scene1"):
        AlignmentDataModule(train_timelapse=(s1, s2), val_timelapse=(str(folders / "." / "scene1"),))
    with pytest.raises(ValueError, match=r"train_images and val_timelapse share .*scene2"):
        AlignmentDataModule(train_images=(s2,), val_timelapse=(s2,))
    with pytest.raises(ValueError, match="train_images and train_timelapse"):
        AlignmentDataModule(val_images=(a,))
    for arguments, name in (
        ({"photometric": "strong"}, "photometric"),
        ({"batch_size": 0}, "batch_size"),
        ({"size": (0, 4)}, "size"),
        ({"val_magnitude": (2.0, 1.0)}, "val_magnitude"),
        ({"warp": "similarity"}, "warp"),
        ({"pairs_per_scene": 0}, "pairs_per_scene"),
        ({"val_seed": -2}, "val_seed"),
        ({"fov": 200.0}, "fov"),
        ({"train_timelapse": (a, str(folders / "missing"))}, "train_timelapse"),
    ):
        with pytest.raises(ValueError, match=name):
            AlignmentDataModule(**{"train_images": (a,), **arguments})


def test_datamodule_from_a_config(folders: Path) -> None:
    """The arguments parse as LightningCLI parses them (jsonargparse, YAML lists for tuples, null for None)."""
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_class_arguments(AlignmentDataModule, "data")
    config = parser.parse_args(
        [f"--data.train_images=[{folders / 'images_a'}]", "--data.size=[32, 48]", "--data.photometric=null"]
    )
    module = AlignmentDataModule(**config.data)
    assert module.hparams["size"] == (32, 48) and module.hparams["photometric"] is None
    assert module.hparams["train_images"] == (str(folders / "images_a"),)


def test_source_cache_is_bounded(folders: Path) -> None:
    pairs = SyntheticPairs(folders / "images_a", size=SIZE, pairs_per_image=1, cache_size=2, photometric=None)
    samples = [pairs[i] for i in (0, 1, 2, 0)]
    assert len(pairs._cache) == 2 and list(pairs._cache) == [2, 0]
    assert torch.equal(samples[0]["reference"], samples[3]["reference"])
    assert len(pickle.loads(pickle.dumps(pairs))._cache) == 0  # workers start empty


def test_datamodule_batches(folders: Path) -> None:
    arguments = {
        "train_images": (str(folders / "images_a"),),
        "train_timelapse": (str(folders / "scene1"), str(folders / "scene2")),
        "val_images": (str(folders / "images_b"),),
        "val_timelapse": (str(folders / "scene3"),),
        "size": SIZE,
        "pairs_per_image": 2,
        "pairs_per_scene": 2,
        "batch_size": 3,
    }
    module = AlignmentDataModule(**arguments)
    assert module.hparams["size"] == SIZE and module.hparams["val_seed"] == 1
    module.setup("fit")
    assert len(module.train_set) == 10 and len(module.val_set) == 6
    train = module.train_dataloader()
    assert len(train) == 3  # drop_last
    batch = next(iter(train))
    assert set(batch) == KEYS
    assert batch["template"].shape == batch["reference"].shape == (3, 3, *SIZE)
    assert batch["matrix"].shape == batch["K"].shape == (3, 3, 3) and batch["valid"].shape == (3, 1, *SIZE)
    assert len(batch["scene"]) == 3 and set(batch["scene"]) <= {"images_a", "scene1", "scene2"}
    val = [b["matrix"] for b in module.val_dataloader()]
    again = [b["matrix"] for b in module.val_dataloader()]
    assert len(val) == 2 and all(torch.equal(x, y) for x, y in zip(val, again, strict=True))  # fixed order
    workers = AlignmentDataModule(**arguments, num_workers=2)
    loader = workers.train_dataloader()
    assert loader.persistent_workers
    other = next(iter(loader))
    for key in KEYS - {"scene"}:
        assert torch.equal(other[key], batch[key]), key
    assert other["scene"] == batch["scene"]
