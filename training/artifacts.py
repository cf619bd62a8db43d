"""Model member artifacts: a folder with model.safetensors and model.json, written atomically.

model.json (the "card") holds the architecture, channel names/units/frames (`inputs`, `targets`
and `commands`, the conditioning channels; absent or empty when none), the dataset's
normalisation (with command_mean/command_std when there are commands) and manifest hash, metrics
and versions. Loading never unpickles.
"""

from __future__ import annotations

import platform
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from forcewatch.base.files import atomic_write_json, sha256_file, staging_dir
from forcewatch.base.manifest import read_manifest
from training.config import ModelConfig
from training.errors import ArtifactError
from training.model import ForceMDN

MODEL_FORMAT = "forcewatch-model"
MODEL_FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "model.json"


def versions() -> dict[str, str]:
    """Versions of the software that made an artifact."""
    import lightning

    import forcewatch

    return {
        "forcewatch": forcewatch.__version__,
        "torch": torch.__version__,
        "lightning": lightning.__version__,
        "python": platform.python_version(),
    }


def save_member(member_dir: Path, model: ForceMDN, card: dict[str, Any]) -> Path:
    """Write model.safetensors + model.json into member_dir (must not exist yet); return it."""
    if member_dir.exists():
        raise ArtifactError(f"{member_dir}: member folder already exists; not overwriting it")
    member_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_dir(member_dir)
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"format": MODEL_FORMAT})
        full = {
            "format": MODEL_FORMAT,
            "format_version": MODEL_FORMAT_VERSION,
            **card,
            "weights_sha256": sha256_file(tmp / WEIGHTS_FILE),
        }
        atomic_write_json(tmp / CARD_FILE, full)
        (tmp / WEIGHTS_FILE).chmod(0o644)
        tmp.rename(member_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return member_dir


def read_card(member_dir: Path) -> dict[str, Any]:
    """Parse and check model.json of a member folder."""
    return read_manifest(
        member_dir / CARD_FILE,
        "model card",
        ArtifactError,
        format=MODEL_FORMAT,
        max_version=MODEL_FORMAT_VERSION,
        required=("architecture", "inputs", "targets", "normalization", "L"),
        missing=f"{member_dir}: not a model member ({CARD_FILE} missing)",
    )


def command_names_of(card: dict[str, Any]) -> tuple[str, ...]:
    """The command channels a member is conditioned on (empty for velocity-only members)."""
    try:
        return tuple(str(c["name"]) for c in card.get("commands") or [])
    except (KeyError, TypeError) as exc:
        raise ArtifactError(f"model card: malformed 'commands' ({exc!r})") from None


def model_from_card(card: dict[str, Any]) -> ForceMDN:
    """An untrained ForceMDN with the architecture recorded in a card."""
    arch = dict(card["architecture"])
    input_dim, target_dim = int(arch.pop("input_dim")), int(arch.pop("target_dim"))
    arch.pop("type", None)
    return ForceMDN(ModelConfig(**arch), input_dim, target_dim)


def load_member(member_dir: Path | str) -> tuple[ForceMDN, dict[str, Any]]:
    """(model in eval mode, card) of a member folder; weights from safetensors, never pickle."""
    root = Path(member_dir)
    card = read_card(root)
    weights = root / WEIGHTS_FILE
    if not weights.is_file():
        raise ArtifactError(f"{root}: {WEIGHTS_FILE} missing")
    expected = card.get("weights_sha256")
    if expected is not None and sha256_file(weights) != expected:
        raise ArtifactError(f"{weights}: sha256 does not match {CARD_FILE} (file changed)")
    model = model_from_card(card)
    try:
        state = load_file(str(weights))
        model.load_state_dict(state, strict=True)
    except (RuntimeError, OSError) as exc:
        msg = str(exc).splitlines()[0]
        raise ArtifactError(f"{weights}: weights do not fit the architecture ({msg})") from None
    model.eval()
    return model, card
