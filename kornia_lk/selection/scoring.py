"""Scoring a pyramid's channels on frames of several sequences: the :class:`ChannelSelection` they give."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from kornia_lk.pyramids import PyramidLevel, level_names, pyramid_levels
from kornia_lk.selection.channels import ChannelSelection
from kornia_lk.selection.pyramid import describe_pyramid
from kornia_lk.selection.scores import channel_energy, level_instability, texturedness

__all__ = ["DEAD_FRACTION", "score_channels"]

#: A channel is dead when its RMS over the scored frames is below this fraction of the median RMS of the level's
#: channels that are not exactly zero (the ``hed`` VGG-16 has hundreds of channels that are zero over a scene).
DEAD_FRACTION = 1e-3

Progress = Callable[[int, int], None]


def _check_sequences(sequences: Tensor | Sequence[Tensor], warps: Sequence[Tensor | None] | None) -> list[Tensor]:
    if isinstance(sequences, Tensor):
        sequences = [sequences]
    if len(sequences) == 0:
        raise ValueError("sequences must hold at least one (N, 3, H, W) sequence of frames")
    for index, frames in enumerate(sequences):
        if not isinstance(frames, Tensor) or frames.ndim != 4 or frames.shape[0] < 1 or not frames.is_floating_point():
            shape = tuple(frames.shape) if isinstance(frames, Tensor) else type(frames).__name__
            raise ValueError(f"sequences[{index}] must be a float (N, C, H, W) tensor of frames, got {shape}")
    if warps is not None:
        if len(warps) != len(sequences):
            raise ValueError(f"warps has {len(warps)} entries for {len(sequences)} sequences (None: identity)")
        for index, (warp, frames) in enumerate(zip(warps, sequences, strict=True)):
            if warp is not None and (not isinstance(warp, Tensor) or warp.shape != (frames.shape[0], 3, 3)):
                shape = tuple(warp.shape) if isinstance(warp, Tensor) else type(warp).__name__
                raise ValueError(f"warps[{index}] must be ({frames.shape[0]}, 3, 3) pixel matrices, got {shape}")
    return list(sequences)


def _chunks(count: int, size: int) -> list[slice]:
    return [slice(start, min(start + size, count)) for start in range(0, count, size)]


@torch.no_grad()
def score_channels(
    pyramid: Callable[[Tensor], Sequence[Tensor | PyramidLevel]],
    sequences: Tensor | Sequence[Tensor],
    warps: Sequence[Tensor | None] | None = None,
    frame_names: Sequence[Sequence[str]] | None = None,
    gradient: str = "sobel",
    batch_size: int = 4,
    dead_fraction: float = DEAD_FRACTION,
    progress: Progress | None = None,
) -> ChannelSelection:
    """Texturedness, instability and deadness of every channel of every level, averaged over sequences.

    Per sequence, texturedness (:func:`~kornia_lk.selection.texturedness`) and RMS are averaged over its frames and
    instability (:func:`~kornia_lk.selection.level_instability`) over frames 2..N against frame 1; the scores are
    then averaged over the sequences (single-frame sequences give texturedness only). Frames go through the pyramid
    ``batch_size`` at a time; the pyramid runs as it is (put a module in ``eval()`` mode first).

    Args:
        pyramid: any pyramid.
        sequences: ``(N_s, 3, H_s, W_s)`` frames in ``[0, 1]`` per sequence (sizes may differ between sequences),
            e.g. frames of fixed-camera time-lapses.
        warps: per sequence ``None`` (identity: a fixed camera) or ``(N_s, 3, 3)`` pixel matrices from its first
            frame to each frame (a synthetic sequence's true warps).
        frame_names: names of the frames per sequence, recorded in the selection (default ``s{i}f{j}``).
        gradient: the solver's ``gradient`` mode.
        batch_size: frames per pyramid call.
        dead_fraction: see :data:`DEAD_FRACTION`.
        progress: ``progress(done, total)`` after each batch of frames.

    Returns:
        :class:`~kornia_lk.selection.ChannelSelection` without chosen channels (call ``choose``).

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> selection = score_channels(ImagePyramid(2, min_size=8), torch.rand(3, 3, 32, 32))
        >>> selection.level_names, selection.level_channels, selection.select(count=1)[0].tolist()[0] in (0, 1, 2)
        (['level0', 'level1'], [3, 3], True)
    """
    sequences = _check_sequences(sequences, warps)
    if frame_names is None:
        frame_names = [[f"s{s}f{f}" for f in range(frames.shape[0])] for s, frames in enumerate(sequences)]
    elif [len(names) for names in frame_names] != [frames.shape[0] for frames in sequences]:
        raise ValueError("frame_names must name every frame of every sequence")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    total = sum(len(_chunks(frames.shape[0], batch_size)) for frames in sequences)
    done, names, per_sequence = 0, None, []
    for index, frames in enumerate(sequences):
        warp = None if warps is None else warps[index]
        sums = _SequenceSums()
        for part in _chunks(frames.shape[0], batch_size):
            levels = pyramid_levels(pyramid, frames[part])
            if names is None:
                names = level_names(levels)
            elif level_names(levels) != names:
                raise ValueError(f"sequence {index}: the pyramid returned levels {level_names(levels)}, not {names}")
            sums.add(levels, part, None if warp is None else warp[max(part.start, 1) : part.stop], gradient)
            done += 1
            if progress is not None:
                progress(done, total)
        per_sequence.append(sums.means(frames.shape[0]))
    texture = [torch.stack([seq[0][i] for seq in per_sequence]).mean(dim=0) for i in range(len(names))]
    energy = [torch.stack([seq[1][i] for seq in per_sequence]).mean(dim=0) for i in range(len(names))]
    stability = [torch.stack([seq[2][i] for seq in per_sequence]).nanmean(dim=0) for i in range(len(names))]
    kind, weights = describe_pyramid(pyramid)
    return ChannelSelection(
        pyramid=kind,
        weights=weights,
        level_names=names,
        level_channels=[t.numel() for t in texture],
        texturedness=texture,
        instability=stability,
        alive=[_alive(e, t, dead_fraction) for e, t in zip(energy, texture, strict=True)],
        frames=[list(names_) for names_ in frame_names],
    )


class _SequenceSums:
    """Running per-level sums of one sequence: texturedness and RMS over its frames, instability over frames 2..N
    against frame 1 (with the number of frames where it was defined)."""

    def __init__(self) -> None:
        self.first: list[PyramidLevel] | None = None
        self.texture: list[Tensor] | None = None
        self.energy: list[Tensor] | None = None
        self.unstable: list[Tensor] | None = None
        self.defined: list[Tensor] | None = None

    def add(self, levels: list[PyramidLevel], part: slice, warps: Tensor | None, gradient: str) -> None:
        if self.first is None:
            self.first = [level.with_features(level.features[:1]) for level in levels]
        self.texture = _plus(self.texture, [t.sum(dim=0) for t in texturedness(levels, gradient)])
        self.energy = _plus(self.energy, [e.sum(dim=0) for e in channel_energy(levels)])
        skip = 1 if part.start == 0 else 0  # frame 1 is the reference, not scored against itself
        if part.stop - part.start > skip:
            scores = [
                level_instability(first, level.with_features(level.features[skip:]), warps)
                for first, level in zip(self.first, levels, strict=True)
            ]
            self.unstable = _plus(self.unstable, [s.nan_to_num(nan=0.0).sum(dim=0) for s in scores])
            self.defined = _plus(self.defined, [(~s.isnan()).sum(dim=0) for s in scores])

    def means(self, count: int) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        texture = [t / count for t in self.texture]
        if self.unstable is None:
            stability = [torch.full_like(t, torch.nan) for t in texture]
        else:
            stability = [
                torch.where(n > 0, s / n.clamp_min(1), torch.nan)
                for s, n in zip(self.unstable, self.defined, strict=True)
            ]
        return texture, [e / count for e in self.energy], stability


def _plus(total: list[Tensor] | None, values: list[Tensor]) -> list[Tensor]:
    return values if total is None else [a + b for a, b in zip(total, values, strict=True)]


def _alive(energy: Tensor, texture: Tensor, dead_fraction: float) -> Tensor:
    """Channels whose RMS is above ``dead_fraction`` of the median RMS of the non-zero ones, with some texture."""
    nonzero = energy[energy > 0]
    if nonzero.numel() == 0:
        return torch.zeros_like(energy, dtype=torch.bool)
    return (energy > dead_fraction * nonzero.median()) & (texture > 0)
