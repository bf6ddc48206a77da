"""A channel selection: per-level channel scores, the channels chosen from them, and its JSON file."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.checks import channel_subsets, check_count, check_number
from kornia_lk.io import write_atomic

__all__ = ["CRITERIA", "FORMAT", "ChannelSelection"]

#: Values of ``criterion`` in :meth:`ChannelSelection.select`.
CRITERIA = ("texturedness", "stability", "combined")

#: The ``format`` field of a selection's JSON file.
FORMAT = "kornia-lk channel selection 1"


@dataclass
class ChannelSelection:
    """Per-level channel scores of one pyramid and, optionally, the channels chosen from them.

    Scores come from :func:`~kornia_lk.selection.score_channels`; :meth:`select` ranks channels by them and
    :meth:`choose` stores a choice (``channels``), which is what ``LucasKanade(channels=selection)``, the tracker
    and ``--channels FILE`` use. Dead channels (``alive`` false: (near) zero over every scored frame, or without any
    gradient) are never selected, by any criterion nor by :meth:`random`.

    Attributes:
        pyramid: the pyramid's kind (``"vgg16"``, ``"rgb"``, ``"torchvision:resnet18"``, ...).
        weights: its weights (``"hed"``, ``"imagenet"``, a file name) or ``None``.
        level_names: the scored levels, finest first.
        level_channels: each level's number of channels.
        texturedness: per level ``(C_l,)``: mean over the frames of the smallest eigenvalue of the channel's
            structure tensor (higher: more texture).
        instability: per level ``(C_l,)``: mean normalised SSD between a frame's features and the first frame's
            warped onto it (lower: more stable), ``NaN`` for dead channels or where it was not scored.
        alive: per level ``(C_l,)`` bool.
        frames: the frames scored, one list of names per sequence.
        channels: per level ``(C'_l,)`` sorted int64 channel indices, or ``None`` when no choice was made.
        rule: how ``channels`` were chosen (e.g. ``{"criterion": "combined", "fraction": 0.1}``).
    """

    pyramid: str
    weights: str | None
    level_names: list[str]
    level_channels: list[int]
    texturedness: list[Tensor]
    instability: list[Tensor]
    alive: list[Tensor]
    frames: list[list[str]] = field(default_factory=list)
    channels: list[Tensor] | None = None
    rule: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        levels = len(self.level_names)
        if levels == 0 or len(set(self.level_names)) != levels:
            raise ValueError(f"level_names must name at least one level, each once, got {self.level_names}")
        for name in ("level_channels", "texturedness", "instability", "alive"):
            if len(getattr(self, name)) != levels:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {levels} levels")
        self.level_channels = [check_count(c, "level_channels", minimum=1) for c in self.level_channels]
        self.texturedness = [torch.as_tensor(t, dtype=torch.float64).cpu() for t in self.texturedness]
        self.instability = [torch.as_tensor(s, dtype=torch.float64).cpu() for s in self.instability]
        self.alive = [torch.as_tensor(a, dtype=torch.bool).cpu() for a in self.alive]
        for name, count, *scores in zip(
            self.level_names, self.level_channels, self.texturedness, self.instability, self.alive, strict=True
        ):
            if any(tuple(score.shape) != (count,) for score in scores):
                raise ValueError(f"level {name}: scores must have shape ({count},), one value per channel")
        if self.channels is not None:
            self.channels = self._checked_channels(self.channels)

    # -- choosing -------------------------------------------------------------------------------------------------
    def counts(self, fraction: float | None = None, count: int | None = None) -> list[int]:
        """Channels to keep per level: ``round(fraction * C_l)`` (at least 1) or ``count``, at most the alive."""
        if (fraction is None) == (count is None):
            raise ValueError("give exactly one of fraction (in (0, 1]) and count (an int >= 1)")
        if fraction is not None:
            fraction = check_number(fraction, "fraction", minimum=0.0, above=True)
            if fraction > 1.0:
                raise ValueError(f"fraction must be in (0, 1], got {fraction}")
            wanted = [max(1, round(fraction * c)) for c in self.level_channels]
        else:
            wanted = [check_count(count, "count", minimum=1)] * len(self.level_names)
        empty = [name for name, alive in zip(self.level_names, self.alive, strict=True) if not bool(alive.any())]
        if empty:
            raise ValueError(
                f"level(s) {', '.join(empty)} have no alive channel on the scored frames (all (near) zero): score "
                "on more or larger frames, or leave those levels out of the pyramid"
            )
        return [min(n, int(alive.sum())) for n, alive in zip(wanted, self.alive, strict=True)]

    def ranking(self, criterion: str = "combined") -> list[Tensor]:
        """Per level, the alive channels best first under ``criterion``.

        ``"texturedness"``: largest texturedness first; ``"stability"``: smallest instability first; ``"combined"``:
        the mean of the two rank fractions (each channel's rank among the alive ones, 0 best, divided by their
        number), ties broken by texturedness. Levels without stability scores rank by texturedness.
        """
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
        rankings = []
        for texture, unstable, alive in zip(self.texturedness, self.instability, self.alive, strict=True):
            candidates = alive.nonzero().flatten()
            texture, unstable = texture[candidates], unstable[candidates]
            scored = bool(torch.isfinite(unstable).all()) and criterion != "texturedness"
            if not scored:
                order = _order(-texture)
            elif criterion == "stability":
                order = _order(unstable, -texture)
            else:
                combined = (_rank_fraction(-texture) + _rank_fraction(unstable)) / 2
                order = _order(combined, -texture)
            rankings.append(candidates[order])
        return rankings

    def select(
        self, fraction: float | None = None, count: int | None = None, criterion: str = "combined"
    ) -> list[Tensor]:
        """The best channels of each level, as sorted ``(C'_l,)`` int64 indices usable as ``LucasKanade(channels=)``.

        Args:
            fraction: share of each level's channels to keep, in ``(0, 1]`` (at least one channel).
            count: or a number of channels per level.
            criterion: one of :data:`CRITERIA` (see :meth:`ranking`).
        """
        counts = self.counts(fraction, count)
        return [order[:n].sort().values for order, n in zip(self.ranking(criterion), counts, strict=True)]

    def random(
        self, fraction: float | None = None, generator: torch.Generator | None = None, count: int | None = None
    ) -> list[Tensor]:
        """Random subsets of the alive channels of the same sizes as :meth:`select`'s, the baseline of a study;
        reproducible from a seeded CPU ``generator``."""
        counts = self.counts(fraction, count)
        subsets = []
        for alive, n in zip(self.alive, counts, strict=True):
            candidates = alive.nonzero().flatten()
            draw = torch.randperm(candidates.numel(), generator=generator)[:n]
            subsets.append(candidates[draw].sort().values)
        return subsets

    def choose(
        self, fraction: float | None = None, count: int | None = None, criterion: str = "combined"
    ) -> ChannelSelection:
        """This selection with :meth:`select`'s channels stored as ``channels`` (and the rule that chose them)."""
        channels = self.select(fraction, count, criterion)
        rule = {"criterion": criterion, **({"fraction": fraction} if fraction is not None else {"count": count})}
        return replace(self, channels=channels, rule=rule)

    def with_channels(self, channels: Sequence[Tensor | Sequence[int]], rule: Mapping[str, Any]) -> ChannelSelection:
        """This selection with given ``channels`` (one index set per level, e.g. from :meth:`random`)."""
        return replace(self, channels=self._checked_channels(channels), rule=dict(rule))

    def _checked_channels(self, channels: Sequence[Tensor | Sequence[int]]) -> list[Tensor]:
        """Per-level indices checked by :func:`~kornia_lk.checks.channel_subsets`, then against each level's
        channel count; sorted, each once."""
        if len(channels) != len(self.level_names):
            raise ValueError(f"channels has {len(channels)} entries for {len(self.level_names)} levels")
        checked = []
        for name, count, subset in zip(self.level_names, self.level_channels, channel_subsets(channels), strict=True):
            if subset is None:
                raise ValueError(f"channels of level {name} must be a non-empty 1-D integer tensor, got None")
            if int(subset.max()) >= count:
                raise ValueError(f"channels of level {name} must be indices in [0, {count}), got {subset.tolist()}")
            checked.append(subset.unique())
        return checked

    # -- use ------------------------------------------------------------------------------------------------------
    def subsets(self) -> dict[str, Tensor]:
        """The chosen channels by level name; ``ValueError`` when none were chosen."""
        if self.channels is None:
            raise ValueError(
                "this ChannelSelection holds scores but no chosen channels: call choose(fraction=...) first"
            )
        return dict(zip(self.level_names, self.channels, strict=True))

    def check_pyramid(self, pyramid: str, weights: str | None = None, level_names: Sequence[str] | None = None) -> None:
        """Raise ``ValueError`` naming the mismatch when this selection was scored on another pyramid, other weights,
        or lacks one of ``level_names``."""
        if pyramid != self.pyramid or (weights != self.weights and (weights, self.weights) != (None, None)):
            raise ValueError(
                f"channel selection was scored on pyramid {self.pyramid!r} with weights {self.weights!r}, "
                f"not on {pyramid!r} with weights {weights!r}"
            )
        missing = [name for name in level_names or () if name not in self.level_names]
        if missing:
            raise ValueError(
                f"channel selection has no channels for level(s) {', '.join(missing)}: it covers "
                f"{', '.join(self.level_names)}"
            )

    def level_subset(self, name: str, channels: int) -> Tensor | None:
        """The chosen indices of level ``name`` whose features have ``channels`` channels: ``None`` when they hold
        the chosen channels already (a selected pyramid's output); ``ValueError`` for an unknown level or a count
        that is neither the level's nor the choice's."""
        subsets = self.subsets()
        if name not in subsets:
            raise ValueError(
                f"channel selection has no channels for level {name!r}: it covers {', '.join(self.level_names)}"
            )
        full = self.level_channels[self.level_names.index(name)]
        chosen = subsets[name]
        if channels == chosen.numel():
            return None
        if channels != full:
            raise ValueError(
                f"level {name} has {channels} channels; the channel selection expects {full} (all) or "
                f"{chosen.numel()} (the chosen ones)"
            )
        return chosen

    # -- files ----------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON document of :meth:`save` (scores as lists, ``NaN`` as ``null``)."""
        return {
            "format": FORMAT,
            "pyramid": self.pyramid,
            "weights": self.weights,
            "frames": self.frames,
            "rule": self.rule,
            "levels": [
                {
                    "name": name,
                    "channels": count,
                    "selected": None if self.channels is None else self.channels[index].tolist(),
                    "alive": self.alive[index].tolist(),
                    "texturedness": _json_floats(self.texturedness[index]),
                    "instability": _json_floats(self.instability[index]),
                }
                for index, (name, count) in enumerate(zip(self.level_names, self.level_channels, strict=True))
            ],
        }

    @classmethod
    def from_dict(cls, document: Mapping[str, Any]) -> ChannelSelection:
        """The selection of a :meth:`to_dict` document; ``ValueError`` naming what is missing or malformed."""
        if not isinstance(document, Mapping) or document.get("format") != FORMAT:
            raise ValueError(f"not a channel selection document (expected format {FORMAT!r})")
        try:
            levels = document["levels"]
            selected = [level["selected"] for level in levels]
            if any(s is None for s in selected) and not all(s is None for s in selected):
                raise ValueError("either every level or none has selected channels")
            return cls(
                pyramid=str(document["pyramid"]),
                weights=document["weights"],
                level_names=[str(level["name"]) for level in levels],
                level_channels=[level["channels"] for level in levels],
                texturedness=[_tensor_floats(level["texturedness"]) for level in levels],
                instability=[_tensor_floats(level["instability"]) for level in levels],
                alive=[torch.tensor(level["alive"], dtype=torch.bool) for level in levels],
                frames=[list(map(str, names)) for names in document.get("frames", [])],
                channels=None if selected[0] is None else [torch.tensor(s, dtype=torch.long) for s in selected],
                rule=dict(document.get("rule", {})),
            )
        except (KeyError, TypeError) as error:
            raise ValueError(f"malformed channel selection document: {error!r}") from error

    def save(self, path: str | Path) -> None:
        """Write the selection to ``path`` as JSON, atomically (one line per level)."""
        document = self.to_dict()
        levels = document.pop("levels")
        head = json.dumps(document, indent=1)[:-2]  # without the closing "\n}"
        body = ",\n  ".join(json.dumps(level) for level in levels)
        write_atomic(path, f'{head},\n "levels": [\n  {body}\n ]\n}}\n')

    @classmethod
    def load(cls, path: str | Path) -> ChannelSelection:
        """Read a selection :meth:`save` wrote; ``ValueError`` naming ``path`` when it is missing or not one."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"channel selection file {str(path)!r} not found")
        try:
            document = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ValueError(f"channel selection file {str(path)!r} is not JSON: {error}") from error
        try:
            return cls.from_dict(document)
        except ValueError as error:
            raise ValueError(f"channel selection file {str(path)!r}: {error}") from error

    def __repr__(self) -> str:
        chosen = "none" if self.channels is None else [c.numel() for c in self.channels]
        return (
            f"ChannelSelection(pyramid={self.pyramid!r}, weights={self.weights!r}, levels={self.level_names}, "
            f"channels={self.level_channels}, chosen={chosen}, rule={self.rule})"
        )


def _order(primary: Tensor, secondary: Tensor | None = None) -> Tensor:
    """Indices sorting ``primary`` ascending, ties by ``secondary`` ascending, then by index (stable)."""
    order = torch.arange(primary.numel())
    if secondary is not None:
        order = order[torch.sort(secondary[order], stable=True).indices]
    return order[torch.sort(primary[order], stable=True).indices]


def _rank_fraction(values: Tensor) -> Tensor:
    """Each value's rank (ascending, 0 first) divided by the number of values."""
    ranks = torch.empty(values.numel(), dtype=torch.float64)
    ranks[_order(values)] = torch.arange(values.numel(), dtype=torch.float64)
    return ranks / max(values.numel(), 1)


def _json_floats(values: Tensor) -> list[float | None]:
    return [v if math.isfinite(v) else None for v in values.tolist()]


def _tensor_floats(values: Sequence[float | None]) -> Tensor:
    return torch.tensor([math.nan if v is None else float(v) for v in values], dtype=torch.float64)
