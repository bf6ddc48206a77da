"""Datasets of template/reference pairs with exact ground truth, for fine-tuning pyramids for alignment.

:class:`SyntheticPairs` warps single images (a random homography or camera rotation, then a photometric change of
the reference); :class:`TimeLapsePairs` pairs two frames of one fixed camera (a real lighting change) and applies
the synthetic warp to the second on top. Both give the samples the training module reads:

- ``"template"``, ``"reference"``: ``(3, H, W)`` float32 RGB in ``[0, 1]`` (the reference is the changed side);
- ``"matrix"``: ``(3, 3)`` float32 ground truth template -> reference, ``x_r ~ M x_t``, pixel centres at integers;
- ``"K"``: ``(3, 3)`` float32 intrinsics of the crop (:func:`~kornia_lk.training.warps.crop_intrinsics`);
- ``"valid"``: ``(1, H, W)`` float32, 1 where the reference pixel was sampled inside the source (0 elsewhere, where
  the reference is 0 too);
- ``"scene"``: the folder name (a file's stem for a file given alone; ``"image{i}"`` for in-memory tensors).

Item ``i`` is a pure function of ``(seed, i)``: its draws come from a generator seeded from both, and the photometric
change (kornia draws from the global generator) runs in :func:`torch.random.fork_rng` under a seed drawn from it, so
items agree across workers and orders and the global generator is left as it was. Decoded, resized sources are
kept in a small per-dataset cache (``cache_size`` of them and at most :data:`CACHE_BYTES`, least recently used
dropped; not pickled to workers).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from numbers import Integral
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from kornia_lk.checks import check_number, check_unit_range
from kornia_lk.io import image_size, load_image
from kornia_lk.training.pairs import cut_pair, resize_source, source_size
from kornia_lk.training.photometric import Photometric
from kornia_lk.training.warps import WARPS, crop_intrinsics, random_warp, warp_reach

__all__ = [
    "CACHE_BYTES",
    "DEFAULT_MAGNITUDE",
    "IMAGE_SUFFIXES",
    "SyntheticPairs",
    "TimeLapsePairs",
    "check_magnitude",
    "check_photometric",
    "check_size",
    "check_warp",
    "image_files",
    "item_generator",
]

#: File suffixes (any case) :func:`image_files` lists.
IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".pgm", ".png", ".ppm", ".tif", ".tiff")

#: Most bytes of resized sources a dataset keeps (besides ``cache_size``): an upscaled panorama frame takes 20 MB.
CACHE_BYTES = 512 * 2**20

#: ``magnitude`` when none is given: mean corner shift in pixels, rotation angle in radians.
DEFAULT_MAGNITUDE = {"homography": (2.0, 16.0), "rotation": (0.0, 0.25)}

Images = str | Path | Tensor | Sequence[str | Path | Tensor]


def image_files(folder: str | Path) -> list[Path]:
    """The image files directly in ``folder`` (suffixes :data:`IMAGE_SUFFIXES`), sorted by name.

    Raises:
        ValueError: ``folder`` is not a folder or holds no image file; the message names it.
    """
    path = Path(folder)
    if not path.is_dir():
        raise ValueError(f"image folder {str(path)!r} not found")
    files = sorted(item for item in path.iterdir() if item.is_file() and item.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"image folder {str(path)!r} holds no image file ({', '.join(IMAGE_SUFFIXES)})")
    return files


def check_size(size: object, name: str = "size") -> tuple[int, int]:
    """``(height, width)``: two integers ``>= 2``; a ``ValueError`` naming ``name`` otherwise."""
    ok = isinstance(size, Sequence) and not isinstance(size, str) and len(size) == 2
    ok = ok and all(isinstance(side, Integral) and not isinstance(side, bool) and side >= 2 for side in size)
    if not ok:
        raise ValueError(f"{name} must be (height, width), two integers >= 2, got {size!r}")
    return int(size[0]), int(size[1])


def check_magnitude(magnitude: object, warp: str, name: str = "magnitude") -> tuple[float, float]:
    """``(low, high)`` with ``0 <= low <= high`` (finite; ``high < pi`` radians for rotations);
    :data:`DEFAULT_MAGNITUDE` of ``warp`` for ``None``. A ``ValueError`` naming ``name`` otherwise."""
    if magnitude is None:
        return DEFAULT_MAGNITUDE[check_warp(warp)]
    unit = "radians" if warp == "rotation" else "pixels of mean corner shift"
    rule = f"{name} must be (low, high) with 0 <= low <= high ({unit})"
    if isinstance(magnitude, str) or not isinstance(magnitude, Sequence) or len(magnitude) != 2:
        raise ValueError(f"{rule}, got {magnitude!r}")
    try:
        low, high = (check_number(value, name, minimum=0.0) for value in magnitude)
    except TypeError:
        raise ValueError(f"{rule}, got {magnitude!r}") from None
    if low > high:
        raise ValueError(f"{rule}, got {magnitude!r}")
    if warp == "rotation" and high >= torch.pi:
        raise ValueError(f"{rule} and high < pi, got {magnitude!r}")
    return low, high


def check_warp(warp: object) -> str:
    """One of :data:`~kornia_lk.training.warps.WARPS`; a ``ValueError`` naming ``warp`` otherwise."""
    if warp not in WARPS:
        raise ValueError(f"warp must be one of {WARPS}, got {warp!r}")
    return str(warp)


def check_photometric(photometric: object) -> Callable[[Tensor], Tensor] | None:
    """``"default"`` -> :class:`~kornia_lk.training.photometric.Photometric()`, ``None`` -> no change, or a module
    (any callable) mapping ``(B, 3, H, W)`` to ``(B, 3, H, W)``."""
    if photometric is None or (callable(photometric) and not isinstance(photometric, str)):
        return photometric
    if photometric == "default":
        return Photometric()
    raise ValueError(
        f"photometric must be 'default', None or an nn.Module mapping (B, 3, H, W) images, got {photometric!r}"
    )


def item_generator(seed: int, index: int) -> torch.Generator:
    """The CPU generator of item ``index`` of a dataset seeded with ``seed`` (a hash of both: no two items of any
    seeds share a stream in practice)."""
    digest = hashlib.blake2b(f"kornia-lk pairs {seed} {index}".encode(), digest_size=8).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest, "little") & (2**63 - 1))


def _check_count(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


class _PairDataset(Dataset):
    """What both datasets share: the checked settings, the source cache and the cutting of one item."""

    def __init__(
        self,
        size: object,
        warp: object,
        magnitude: object,
        photometric: object,
        fov: float,
        seed: int,
        cache_size: int,
    ) -> None:
        self.size = check_size(size)
        self.warp = check_warp(warp)
        self.magnitude = check_magnitude(magnitude, self.warp)
        self.photometric = check_photometric(photometric)
        self.fov = check_number(fov, "fov", minimum=0.0, maximum=180.0, above=True, below=True)
        if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed = int(seed)
        self.cache_size = _check_count(cache_size, "cache_size")
        self.K = crop_intrinsics(*self.size, self.fov, like=torch.zeros((), dtype=torch.float64))
        #: pixels around the crop every source is resized to hold (the warp's reach at the largest magnitude)
        self.reach = warp_reach(self.warp, *self.size, self.magnitude[1], self.K)
        self._cache: OrderedDict[object, Tensor] = OrderedDict()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()
        return state

    def _index(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, Integral):
            raise TypeError(f"index must be an integer, got {type(index).__name__}")
        length = len(self)
        if not -length <= index < length:
            raise IndexError(f"index {index} out of range for {length} pairs")
        return int(index) % length

    def _cached(self, key: object, load: Callable[[], Tensor], size: tuple[int, int] | None = None) -> Tensor:
        """The source ``load()`` gives, resized to ``size`` (by default just large enough for crop and reach)."""
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        image = load()
        if size is None:
            size = source_size(*image.shape[-2:], self.size, self.reach)
        resized = resize_source(image, size)
        self._cache[key] = resized
        while len(self._cache) > 1 and (
            len(self._cache) > self.cache_size or sum(t.nbytes for t in self._cache.values()) > CACHE_BYTES
        ):
            self._cache.popitem(last=False)
        return resized

    def _pair(self, template_source: Tensor, reference_source: Tensor, scene: str, generator: torch.Generator) -> dict:
        height, width = self.size
        matrix = random_warp(self.warp, height, width, self.magnitude, self.K, generator)
        pair = cut_pair(template_source, reference_source, matrix, self.size, generator)
        photometric_seed = int(torch.randint(0, 2**62, (), generator=generator))
        reference, valid = pair["reference"], pair["valid"]
        if self.photometric is not None:
            with torch.random.fork_rng(devices=[]), torch.no_grad():
                torch.manual_seed(photometric_seed)
                reference = self.photometric(reference[None])[0]
            reference = reference.float().clamp(0.0, 1.0) * valid
        return {
            "template": pair["template"],
            "reference": reference,
            "matrix": matrix.float(),
            "K": self.K.float(),
            "valid": valid,
            "scene": scene,
        }


def _sources(images: Images) -> list[tuple[str, Path | Tensor]]:
    """``(scene, file or (3, H, W) tensor)`` of every image ``images`` names, checked."""
    if isinstance(images, Tensor):
        entries: list = list(images) if images.ndim == 4 else [images]
    elif isinstance(images, (str, Path)):
        entries = [images]
    elif isinstance(images, Sequence):
        entries = list(images)
    else:
        raise ValueError(f"images must be a folder, an image file, a tensor or a list of them, got {images!r}")
    sources: list[tuple[str, Path | Tensor]] = []
    for entry in entries:
        if isinstance(entry, Tensor):
            name = f"images[{len(sources)}]"
            if entry.ndim != 3 or entry.shape[0] not in (1, 3) or not entry.is_floating_point():
                raise ValueError(f"{name} must be a (3, H, W) (or (1, H, W)) float tensor, got {tuple(entry.shape)}")
            if min(entry.shape[-2:]) < 2:
                raise ValueError(f"{name} must be at least 2x2 pixels, got {tuple(entry.shape)}")
            check_unit_range(entry, name)
            image = entry.detach().cpu().float().expand(3, -1, -1).contiguous()
            sources.append((f"image{len(sources)}", image))
        elif isinstance(entry, (str, Path)):
            path = Path(entry)
            if path.is_dir():
                sources.extend((path.resolve().name, file) for file in image_files(path))
            elif path.is_file():
                sources.append((path.stem, path))
            else:
                raise ValueError(f"images: {str(path)!r} is neither an image file nor a folder")
        else:
            raise ValueError(f"images must hold folders, image files or tensors, got {type(entry).__name__}")
    if not sources:
        raise ValueError("images must name at least one image (a folder, a file or a (3, H, W) tensor)")
    return sources


class SyntheticPairs(_PairDataset):
    """Pairs cut from single images: a crop, and the crop warped by a random homography or camera rotation.

    Args:
        images: a folder, an image file, a ``(3, H, W)`` float tensor in ``[0, 1]`` (or ``(N, 3, H, W)``), or a list
            of them.
        size: ``(H, W)`` of the pairs.
        warp: ``"homography"`` (4-point perturbation with a mean corner shift ``~ U(magnitude)`` pixels, see
            :func:`~kornia_lk.training.warps.random_homography`) or ``"rotation"`` (``K R K^-1``, angle
            ``~ U(magnitude)`` radians, axis uniform on the sphere).
        magnitude: ``(low, high)``; ``None`` for :data:`DEFAULT_MAGNITUDE` of the warp (``(2, 16)`` pixels,
            ``(0, 0.25)`` radians).
        photometric: ``"default"`` (:class:`~kornia_lk.training.photometric.Photometric`), ``None``, or a module
            mapping ``(B, 3, H, W)`` to ``(B, 3, H, W)``, applied to the reference.
        pairs_per_image: pairs cut from each image (item ``i`` comes from image ``i // pairs_per_image``).
        fov: horizontal field of view of the crop, degrees (``K`` of every sample).
        seed: the seed the items are drawn from.
        cache_size: decoded sources kept in memory.

    Example:
        >>> pairs = SyntheticPairs(torch.rand(3, 40, 60), size=(32, 48), pairs_per_image=2)
        >>> sample = pairs[1]
        >>> len(pairs), sample["reference"].shape, sample["matrix"].shape, sample["scene"]
        (2, torch.Size([3, 32, 48]), torch.Size([3, 3]), 'image0')
    """

    def __init__(
        self,
        images: Images,
        size: tuple[int, int] = (224, 224),
        warp: str = "homography",
        magnitude: tuple[float, float] | None = None,
        photometric: str | nn.Module | None = "default",
        pairs_per_image: int = 16,
        fov: float = 60.0,
        seed: int = 0,
        cache_size: int = 32,
    ) -> None:
        super().__init__(size, warp, magnitude, photometric, fov, seed, cache_size)
        self.pairs_per_image = _check_count(pairs_per_image, "pairs_per_image")
        self.sources = _sources(images)

    def __len__(self) -> int:
        return len(self.sources) * self.pairs_per_image

    def __getitem__(self, index: int) -> dict:
        index = self._index(index)
        source_index = index // self.pairs_per_image
        scene, source = self.sources[source_index]
        load = (lambda: source) if isinstance(source, Tensor) else (lambda: load_image(source)[0])
        image = self._cached(source_index, load)
        return self._pair(image, image, scene, item_generator(self.seed, index))


class TimeLapsePairs(_PairDataset):
    """Pairs of two different frames of one fixed camera, cut with the same crop, the reference warped on top.

    The lighting change is the real one between the frames (``photometric`` adds to it); the ground truth is the
    synthetic warp (the camera does not move). All frames of a scene are resized to the size its first frame
    needs, so that one crop geometry holds for both.

    Args:
        scenes: a folder or a list of folders, each the frames of one fixed camera (at least 2).
        size: as :class:`SyntheticPairs`.
        warp: ``"rotation"`` (default) or ``"homography"``.
        magnitude: as :class:`SyntheticPairs`.
        photometric: ``None`` (default), ``"default"`` or a module, applied to the reference.
        pairs_per_scene: pairs per scene (item ``i`` comes from scene ``i // pairs_per_scene``).
        fov: as :class:`SyntheticPairs`.
        seed: as :class:`SyntheticPairs`.
        cache_size: as :class:`SyntheticPairs`.
    """

    def __init__(
        self,
        scenes: str | Path | Sequence[str | Path],
        size: tuple[int, int] = (224, 224),
        warp: str = "rotation",
        magnitude: tuple[float, float] | None = None,
        photometric: str | nn.Module | None = None,
        pairs_per_scene: int = 64,
        fov: float = 60.0,
        seed: int = 0,
        cache_size: int = 32,
    ) -> None:
        super().__init__(size, warp, magnitude, photometric, fov, seed, cache_size)
        self.pairs_per_scene = _check_count(pairs_per_scene, "pairs_per_scene")
        folders = [scenes] if isinstance(scenes, (str, Path)) else scenes
        if not isinstance(folders, Sequence) or not folders:
            raise ValueError(f"scenes must be a folder or a non-empty list of folders, got {scenes!r}")
        self.scenes: list[tuple[str, list[Path]]] = []
        for folder in folders:
            if not isinstance(folder, (str, Path)):
                raise ValueError(f"scenes must hold folders (str or Path), got {type(folder).__name__}")
            frames = image_files(folder)
            if len(frames) < 2:
                raise ValueError(f"scenes: time-lapse scene {str(folder)!r} has {len(frames)} frame, needs at least 2")
            self.scenes.append((Path(folder).resolve().name, frames))
        self._sizes: dict[int, tuple[int, int]] = {}

    def __len__(self) -> int:
        return len(self.scenes) * self.pairs_per_scene

    def _scene_size(self, scene: int) -> tuple[int, int]:
        if scene not in self._sizes:
            self._sizes[scene] = source_size(*image_size(self.scenes[scene][1][0]), self.size, self.reach)
        return self._sizes[scene]

    def __getitem__(self, index: int) -> dict:
        index = self._index(index)
        scene = index // self.pairs_per_scene
        name, frames = self.scenes[scene]
        generator = item_generator(self.seed, index)
        first, second = torch.randperm(len(frames), generator=generator)[:2].tolist()
        size = self._scene_size(scene)
        template = self._cached(frames[first], lambda: load_image(frames[first])[0], size)
        reference = self._cached(frames[second], lambda: load_image(frames[second])[0], size)
        return self._pair(template, reference, name, generator)
