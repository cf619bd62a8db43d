"""Incremental mixtures: mixture.json lists members with sha256, weights and training data.

Members are folders next to mixture.json (see `training.artifacts`). Adding a member never
touches existing members' files; only mixture.json is rewritten (atomically).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from forcewatch.base.files import atomic_write_json, sha256_file
from forcewatch.base.manifest import read_manifest
from training.artifacts import (
    CARD_FILE,
    WEIGHTS_FILE,
    command_names_of,
    load_member,
    versions,
)
from training.errors import ArtifactError
from training.model import ForceMDN
from training.scorer import MemberScorer, MixtureScorer

MIXTURE_FORMAT = "forcewatch-mixture"
MIXTURE_FORMAT_VERSION = 1
MIXTURE_FILE = "mixture.json"
Weighting = Literal["data_share", "given"]


@dataclass(frozen=True)
class MemberEntry:
    """One member as listed in mixture.json; path is relative to the mixture's folder."""

    path: str
    weights_sha256: str
    card_sha256: str
    weight: float
    data: dict[str, Any]  # dataset path, info_sha256, train_windows

    def to_json(self) -> dict[str, Any]:
        """Plain dict for mixture.json."""
        return {
            "path": self.path,
            "weights_sha256": self.weights_sha256,
            "card_sha256": self.card_sha256,
            "weight": self.weight,
            "data": self.data,
        }

    @staticmethod
    def from_json(data: dict[str, Any], where: str) -> MemberEntry:
        """Parse one member entry; ArtifactError names the file and the missing key."""
        try:
            return MemberEntry(
                str(data["path"]),
                str(data["weights_sha256"]),
                str(data["card_sha256"]),
                float(data["weight"]),
                dict(data["data"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"{where}: malformed member entry ({exc!r})") from None


def entry_for(
    mixture_dir: Path, member_dir: Path, data: dict[str, Any], weight: float = 1.0
) -> MemberEntry:
    """A MemberEntry for a member folder inside mixture_dir, hashing its two files."""
    return MemberEntry(
        path=member_dir.relative_to(mixture_dir).as_posix(),
        weights_sha256=sha256_file(member_dir / WEIGHTS_FILE),
        card_sha256=sha256_file(member_dir / CARD_FILE),
        weight=weight,
        data=data,
    )


def data_share_weights(entries: list[MemberEntry]) -> list[MemberEntry]:
    """Entries re-weighted by each member's share of training windows."""
    counts = [float(e.data.get("train_windows", 0)) for e in entries]
    total = sum(counts)
    if total <= 0:
        raise ArtifactError("cannot weight members by data share: no training window counts")
    return [
        MemberEntry(e.path, e.weights_sha256, e.card_sha256, c / total, e.data)
        for e, c in zip(entries, counts, strict=True)
    ]


def with_given_weight(entries: list[MemberEntry], weight: float) -> list[MemberEntry]:
    """The last entry gets `weight`; the others keep their ratios and share 1 - weight."""
    if not 0.0 < weight < 1.0:
        raise ArtifactError(f"member weight must be in (0, 1), got {weight}")
    old = entries[:-1]
    total = sum(e.weight for e in old)
    scaled = [
        MemberEntry(
            e.path, e.weights_sha256, e.card_sha256, (1.0 - weight) * e.weight / total, e.data
        )
        for e in old
    ]
    last = entries[-1]
    return [
        *scaled,
        MemberEntry(last.path, last.weights_sha256, last.card_sha256, weight, last.data),
    ]


def write_mixture(path: Path, entries: list[MemberEntry], weighting: Weighting) -> Path:
    """Write mixture.json atomically; weights are normalised to sum to 1."""
    total = sum(e.weight for e in entries)
    if not entries or total <= 0:
        raise ArtifactError(f"{path}: a mixture needs at least one member with positive weight")
    data = {
        "format": MIXTURE_FORMAT,
        "format_version": MIXTURE_FORMAT_VERSION,
        "weighting": weighting,
        "members": [{**e.to_json(), "weight": e.weight / total} for e in entries],
        "versions": versions(),
    }
    atomic_write_json(path, data)
    return path


@dataclass
class Mixture:
    """A loaded mixture: entries, their models and cards, and normalised weights."""

    path: Path
    weighting: Weighting
    entries: list[MemberEntry]
    models: list[ForceMDN]
    cards: list[dict[str, Any]]

    @property
    def weights(self) -> list[float]:
        """Member weights, summing to 1."""
        total = sum(e.weight for e in self.entries)
        return [e.weight / total for e in self.entries]

    def member_scorers(self) -> list[MemberScorer]:
        """One raw-unit scorer per member."""
        return [
            MemberScorer(m, c["normalization"], command_names_of(c))
            for m, c in zip(self.models, self.cards, strict=True)
        ]

    def scorer(self, score_steps: int | None = None) -> MixtureScorer:
        """The whole mixture as one module (raw units in, score/member_scores/mean/std out);
        score_steps: score the newest steps of the window only (None: all L)."""
        return MixtureScorer(self.member_scorers(), self.weights, score_steps).eval()


def read_entries(path: Path) -> tuple[Weighting, list[MemberEntry]]:
    """Parse mixture.json without loading members."""
    data = read_manifest(
        path,
        "mixture",
        ArtifactError,
        format=MIXTURE_FORMAT,
        max_version=MIXTURE_FORMAT_VERSION,
        missing=f"{path}: mixture file not found",
    )
    weighting = data.get("weighting")
    if weighting not in ("data_share", "given"):
        raise ArtifactError(f"{path}: weighting {weighting!r} is not 'data_share' or 'given'")
    members = data.get("members")
    if not isinstance(members, list) or not members:
        raise ArtifactError(f"{path}: 'members' must be a non-empty list")
    return weighting, [MemberEntry.from_json(m, str(path)) for m in members]


def verify_entry(mixture_dir: Path, entry: MemberEntry) -> Path:
    """The member's folder after checking both files against the sha256 in mixture.json."""
    member_dir = mixture_dir / entry.path
    for fname, expected in ((WEIGHTS_FILE, entry.weights_sha256), (CARD_FILE, entry.card_sha256)):
        f = member_dir / fname
        if not f.is_file():
            raise ArtifactError(f"{f}: member file listed in {MIXTURE_FILE} is missing")
        if sha256_file(f) != expected:
            raise ArtifactError(f"{f}: sha256 does not match {MIXTURE_FILE} (member changed)")
    return member_dir


def load_mixture(path: Path | str) -> Mixture:
    """Load mixture.json and its members, verifying every member file's sha256."""
    p = Path(path)
    weighting, entries = read_entries(p)
    models, cards = [], []
    for entry in entries:
        model, card = load_member(verify_entry(p.parent, entry))
        models.append(model)
        cards.append(card)
    dims = {
        (tuple(i["name"] for i in c["inputs"]), tuple(t["name"] for t in c["targets"]), int(c["L"]))
        for c in cards
    }
    if len(dims) > 1:
        raise ArtifactError(f"{p}: members disagree on channels or window length {sorted(dims)}")
    commands = [command_names_of(c) for c in cards]
    for i, names in enumerate(commands[1:], start=1):
        if names != commands[0]:
            raise ArtifactError(
                f"{p}: members must share their command channels: member 0 "
                f"({entries[0].path}) has {list(commands[0])}, member {i} "
                f"({entries[i].path}) has {list(names)}"
            )
    return Mixture(p, weighting, entries, models, cards)
