"""The detector bundle on disk: bundle.json, the sha256 of every file, loading and tamper check.

A bundle is a folder (DESIGN.md contract 5)::

    detector.onnx       the whole mixture as one ONNX graph (normalisation inside)
    detector.pt         TorchScript file of the same scorer
    detector_score.onnx the same mixture with only score and member_scores, which the runtime
                        runs every tick (ONNX Runtime runs all nodes whatever is fetched);
                        with a score of the newest K steps it computes no more than those need
    bundle.json         input/output names and shapes, L, rate, channels, units, members, and the
                        sha256 of every other file of the bundle; `inputs.command.channels`
                        names the conditioning input when the graph has one
    calibration.json    reference, threshold and integration rule (added by `calibrate`)

Every file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export.errors import BundleError, TamperedBundleError
from forcewatch.base.files import atomic_write_bytes as atomic_write_bytes
from forcewatch.base.files import atomic_write_json as atomic_write_json
from forcewatch.base.files import sha256_file as sha256_file
from forcewatch.base.manifest import read_json_object, read_manifest

FORMAT_VERSION = 1
BUNDLE_FILE = "bundle.json"
ONNX_FILE = "detector.onnx"
TORCHSCRIPT_FILE = "detector.pt"
SCORE_ONNX_FILE = "detector_score.onnx"
CALIBRATION_FILE = "calibration.json"
INPUT_NAMES = ("velocity", "force")
COMMAND_INPUT = "command"  # the optional conditioning input [B, L, C], after INPUT_NAMES
OUTPUT_NAMES = ("score", "member_scores", "mean", "std")
SCORE_OUTPUT_NAMES = ("score", "member_scores")


def input_names_for(n_commands: int) -> tuple[str, ...]:
    """Graph input names: velocity, force, and command when there are n_commands > 0."""
    return (*INPUT_NAMES, COMMAND_INPUT) if n_commands > 0 else INPUT_NAMES


def read_json(path: Path, what: str) -> dict[str, Any]:
    """Read a JSON object; BundleError naming the file when it is missing or malformed."""
    return read_json_object(path, what, BundleError)


@dataclass(frozen=True)
class BundleInfo:
    """What bundle.json says: window length L, dataset rate [Hz], channels, members, file hashes.

    command_names: channels of the graph's `command` input [B, L, C] (empty when it has none).
    """

    root: Path
    L: int
    rate_hz: float
    input_names: tuple[str, ...]
    target_names: tuple[str, ...]
    members: tuple[dict[str, Any], ...]
    files: dict[str, str]
    raw: dict[str, Any]
    command_names: tuple[str, ...] = ()

    @property
    def graph_inputs(self) -> tuple[str, ...]:
        """Names of the graph's inputs: velocity, force (and command)."""
        return input_names_for(len(self.command_names))

    @property
    def onnx_path(self) -> Path:
        """Path of detector.onnx."""
        return self.root / ONNX_FILE

    @property
    def runtime_onnx_path(self) -> Path:
        """The graph the runtime runs each tick: detector_score.onnx, else detector.onnx."""
        return self.root / (SCORE_ONNX_FILE if SCORE_ONNX_FILE in self.files else ONNX_FILE)

    @property
    def calibration_path(self) -> Path:
        """Path of calibration.json (may not exist before `calibrate`)."""
        return self.root / CALIBRATION_FILE

    @property
    def is_calibrated(self) -> bool:
        """Whether calibration.json is part of the bundle (listed in bundle.json)."""
        return CALIBRATION_FILE in self.files


def verify_files(root: Path, files: Mapping[str, str]) -> None:
    """Check each listed file exists and has the recorded sha256; raise on the first mismatch."""
    for name, expected in sorted(files.items()):
        path = root / name
        if Path(name).name != name:
            raise BundleError(f"{root / BUNDLE_FILE}: file entry {name!r} is not a plain name")
        if not path.is_file():
            raise BundleError(f"{path}: listed in {BUNDLE_FILE} but missing")
        actual = sha256_file(path)
        if actual != expected:
            raise TamperedBundleError(
                f"{path}: sha256 {actual[:12]}… does not match {expected[:12]}… recorded in "
                f"{BUNDLE_FILE}; the file was changed after export, refusing to load it"
            )


def load_bundle(root: Path | str, *, verify: bool = True) -> BundleInfo:
    """Read bundle.json of `root` and (by default) verify the sha256 of every listed file.

    Raises BundleError when bundle.json is missing or malformed, TamperedBundleError when a file
    differs from its recorded hash. A calibration.json not listed in bundle.json is refused too.
    """
    base = Path(root)
    path = base / BUNDLE_FILE
    raw = read_manifest(path, "bundle manifest", BundleError, max_version=FORMAT_VERSION)
    try:
        files = {str(k): str(v) for k, v in dict(raw["files"]).items()}
        info = BundleInfo(
            root=base,
            L=int(raw["L"]),
            rate_hz=float(raw["rate_hz"]),
            input_names=tuple(str(c["name"]) for c in raw["inputs"]["velocity"]["channels"]),
            target_names=tuple(str(c["name"]) for c in raw["inputs"]["force"]["channels"]),
            members=tuple(dict(m) for m in raw["members"]),
            files=files,
            raw=raw,
            command_names=tuple(
                str(c["name"]) for c in raw["inputs"].get("command", {}).get("channels", [])
            ),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{path}: malformed bundle manifest (bad or missing {exc})") from exc
    if ONNX_FILE not in files:
        raise BundleError(f"{path}: {ONNX_FILE} is not listed under 'files'")
    if (base / CALIBRATION_FILE).exists() and CALIBRATION_FILE not in files:
        raise TamperedBundleError(
            f"{base / CALIBRATION_FILE}: not listed in {BUNDLE_FILE}; "
            "it was not written by `forcewatch calibrate`, refusing it"
        )
    if verify:
        verify_files(base, files)
    return info


def register_file(root: Path, name: str) -> None:
    """Record the sha256 of bundle file `name` in bundle.json (rewritten atomically)."""
    path = root / BUNDLE_FILE
    raw = read_json(path, "bundle manifest")
    files = dict(raw.get("files", {}))
    files[name] = sha256_file(root / name)
    raw["files"] = files
    atomic_write_json(path, raw)
