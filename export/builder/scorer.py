"""The scorer to export: a mixture (or one model) with normalisation inside, raw units in/out.

`training.scorer.MixtureScorer` is the per-member module (the parity reference; the graphs hold
its fused twin, `export.builder.fused`); this file loads it from mixture.json and gathers what the
bundle records about it (L, dataset rate, channels and units, members and hashes).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export.errors import ExportError
from pipeline.schema import CHANNELS_BY_NAME
from training.mixture import Mixture, load_mixture
from training.scorer import MixtureScorer


@dataclass(frozen=True)
class ScorerSpec:
    """What the graph expects: window length L, dataset rate [Hz], channels, members;
    command_names: channels of the `command` input (empty when the graph has none)."""

    L: int
    rate_hz: float
    input_names: tuple[str, ...]
    target_names: tuple[str, ...]
    members: tuple[dict[str, Any], ...]
    command_names: tuple[str, ...] = ()

    def channels(self, names: Sequence[str]) -> list[dict[str, str]]:
        """[{name, unit, frame}] of channels from pipeline.schema."""
        out = []
        for n in names:
            ch = CHANNELS_BY_NAME.get(n)
            out.append(
                {"name": n, "unit": ch.unit if ch else "?", "frame": ch.frame.value if ch else "?"}
            )
        return out


def _names(channels: Any, where: str) -> tuple[str, ...]:
    """Channel names from a card's list of names or of {name, ...} dicts."""
    try:
        return tuple(str(c["name"]) if isinstance(c, dict) else str(c) for c in channels)
    except (KeyError, TypeError) as exc:
        raise ExportError(f"{where}: channel list is malformed ({exc!r})") from None


def _rate_hz(card: dict[str, Any], data: dict[str, Any], where: str) -> float:
    """The dataset rate of a member: its card, else the info.json of its training dataset."""
    for key in ("rate_hz", "dataset_rate_hz"):
        if key in card:
            return float(card[key])
    if isinstance(card.get("dataset"), dict) and "rate_hz" in card["dataset"]:
        return float(card["dataset"]["rate_hz"])
    info = Path(str(data.get("path", ""))) / "info.json"
    if info.is_file():
        return float(json.loads(info.read_text())["rate_hz"])
    raise ExportError(
        f"{where}: the member records no dataset rate (rate_hz) and its dataset "
        f"{info} is not there to read it from"
    )


def spec_of(mixture: Mixture) -> ScorerSpec:
    """ScorerSpec of a loaded mixture; ExportError when members disagree on rate or channels."""
    where = str(mixture.path)
    rates: set[float] = set()
    inputs: set[tuple[str, ...]] = set()
    targets: set[tuple[str, ...]] = set()
    commands: set[tuple[str, ...]] = set()
    members: list[dict[str, Any]] = []
    for entry, card in zip(mixture.entries, mixture.cards, strict=True):
        rates.add(_rate_hz(card, entry.data, f"{where} member {entry.path}"))
        inputs.add(_names(card["inputs"], where))
        targets.add(_names(card["targets"], where))
        commands.add(_names(card.get("commands") or [], where))
        members.append(
            {
                "path": entry.path,
                "weight": entry.weight,
                "weights_sha256": entry.weights_sha256,
                "card_sha256": entry.card_sha256,
                "data": entry.data,
            }
        )
    if len(rates) > 1 or len(inputs) > 1 or len(targets) > 1:
        raise ExportError(
            f"{where}: members disagree on dataset rate or channels (rates {sorted(rates)})"
        )
    if len(commands) > 1:
        raise ExportError(f"{where}: members disagree on command channels {sorted(commands)}")
    total = sum(float(m["weight"]) for m in members)
    for m in members:
        m["weight"] = m["weight"] / total
    return ScorerSpec(
        L=int(mixture.cards[0]["L"]),
        rate_hz=rates.pop(),
        input_names=inputs.pop(),
        target_names=targets.pop(),
        members=tuple(members),
        command_names=commands.pop(),
    )


def load_scorer(
    mixture_path: Path | str, score_steps: int | None = None
) -> tuple[MixtureScorer, ScorerSpec, Mixture]:
    """(scorer in eval mode, its spec, the mixture) from mixture.json (member hashes checked)."""
    mixture = load_mixture(mixture_path)
    return mixture.scorer(score_steps).eval(), spec_of(mixture), mixture
