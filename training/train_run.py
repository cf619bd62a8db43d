"""Train one member with Lightning and write its artifacts; build or extend a mixture.

Only global rank zero writes files: under DDP every process runs this code, and the others
return None after `Trainer.fit`.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import (
    Callback,
    EarlyStopping,
    ModelCheckpoint,
    RichProgressBar,
    TQDMProgressBar,
)
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from forcewatch.base.files import (
    AtomicFile,
    atomic_write_json,
    replace_dir,
    resumable_staging_dir,
    sha256_file,
)
from pipeline.window_dataset import INFO_FILE, WindowDataset
from training.artifacts import command_names_of, read_card, save_member, versions
from training.config import TrainConfig
from training.data import WindowDataModule, window_indices
from training.errors import ArtifactError, TrainingError, TrainingInterrupted
from training.evaluate import evaluate_split
from training.mixture import (
    MIXTURE_FILE,
    MemberEntry,
    Weighting,
    data_share_weights,
    entry_for,
    load_mixture,
    read_entries,
    verify_entry,
    with_given_weight,
    write_mixture,
)
from training.module import ForceMDNModule
from training.scorer import MemberScorer

EVAL_FILE = "eval.json"
INTERRUPTED_CKPT = "interrupted.ckpt"


def launcher_is_rank_zero() -> bool:
    """Whether this process is global rank 0 by the launch environment (before DDP starts)."""
    env = os.environ
    if "RANK" in env:
        return env["RANK"] == "0"
    return env.get("NODE_RANK", "0") == "0" and env.get("LOCAL_RANK", "0") == "0"


class EpochHistory(Callback):
    """Records wall time since fit start and the validation NLL after every validation run."""

    def __init__(self) -> None:
        self.start = 0.0
        self.rows: list[dict[str, float]] = []

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.start = time.perf_counter()

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or "val_nll" not in trainer.callback_metrics:
            return
        self.rows.append(
            {
                "epoch": float(trainer.current_epoch),
                "wall_s": time.perf_counter() - self.start,
                "val_nll": float(trainer.callback_metrics["val_nll"]),
            }
        )


class InterruptCheckpoint(Callback):
    """On Ctrl-C, saves a resumable checkpoint of where training stood (atomically, rank zero).

    Lightning catches the KeyboardInterrupt, calls this hook and exits; `saved` is the path.
    Under several processes a checkpoint would need every rank, so only last.ckpt is kept there.
    """

    def __init__(self, dirpath: Path) -> None:
        self.dirpath = dirpath
        self.saved: Path | None = None

    def on_exception(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException
    ) -> None:
        if not isinstance(exception, KeyboardInterrupt) or trainer.world_size != 1:
            return
        self.dirpath.mkdir(parents=True, exist_ok=True)
        final = self.dirpath / INTERRUPTED_CKPT
        with AtomicFile(final) as tmp:
            trainer.save_checkpoint(tmp, weights_only=False)
        self.saved = final


@dataclass
class MemberResult:
    """What train_member produced on rank zero."""

    member_dir: Path
    card: dict[str, Any]
    data: dict[str, Any]  # dataset path, info_sha256, train_windows (for mixture.json)


def _progress_bar(kind: str) -> list[Callback]:
    if kind == "tqdm":
        return [TQDMProgressBar(refresh_rate=20)]
    if kind == "rich":
        return [RichProgressBar()]
    return []


def train_member(
    config: TrainConfig, data_dir: Path, member_dir: Path, log_dir: Path, resume: Path | None = None
) -> MemberResult | None:
    """Fit one ForceMDN on a window dataset; on rank zero write member_dir and return it."""
    dataset = WindowDataset.open(data_dir)
    t = config.trainer
    if t.torch_threads is not None:
        torch.set_num_threads(t.torch_threads)
    pl.seed_everything(t.seed, workers=True, verbose=False)
    dm = WindowDataModule(dataset, config.data, seed=t.seed)
    dm.setup("fit")
    module = ForceMDNModule(
        dataclasses.asdict(config.model),
        dm.input_dim,
        dm.target_dim,
        lr=config.optim.lr,
        weight_decay=config.optim.weight_decay,
    )
    run = _FitRun.start(config, log_dir)
    wall = run.fit(module, dm, resume)
    if not run.trainer.is_global_zero:
        return None
    if run.checkpoint.best_model_path:
        state = torch.load(run.checkpoint.best_model_path, map_location="cpu", weights_only=True)
        module.load_state_dict(state["state_dict"])
    model = module.model.cpu().eval()
    norm = _member_normalization(dataset, dm.command_names)
    val = dataset.split(config.data.val_split)
    member_eval = evaluate_split(
        [MemberScorer(model, norm, dm.command_names)],
        [1.0],
        val,
        dataset.target_names,
        [member_dir.name],
        windows=window_indices(val, config.data.window_step, config.data.normal_only),
    )
    data = {
        "path": str(data_dir),
        "info_sha256": sha256_file(Path(data_dir) / INFO_FILE),
        "train_windows": dm.n_train_windows,
    }
    card = {
        "architecture": {
            "type": "bigru-mdn",
            **dataclasses.asdict(config.model),
            "input_dim": dm.input_dim,
            "target_dim": dm.target_dim,
        },
        "L": dataset.L,
        "rate_hz": dataset.rate_hz,
        "stride": dataset.stride,
        "inputs": dataset.info["inputs"],
        "targets": dataset.info["targets"],
        "commands": dataset.info.get("commands", []) if dm.command_names else [],
        "normalization": norm,
        "dataset": {
            **data,
            "val_windows": member_eval["windows"],
            "splits": [config.data.train_split, config.data.val_split],
        },
        "training": config.to_json(),
        "metrics": run.metrics(dm.n_train_windows, wall, member_eval),
        "versions": versions(),
    }
    save_member(member_dir, model, card)
    return MemberResult(member_dir, card, data)


def _member_normalization(dataset: WindowDataset, commands: Sequence[str]) -> dict[str, Any]:
    """The dataset's normalisation as the member uses it: without command statistics when the
    member sees velocity only (no command channel, or `use_command: false`)."""
    norm = dict(dataset.info["normalization"])
    if not commands:
        norm.pop("command_mean", None)
        norm.pop("command_std", None)
    return norm


@dataclass
class _FitRun:
    """One Lightning fit: the trainer with its loggers and the callbacks whose state the member
    card and an interrupted run need (best/last checkpoint, epoch history, Ctrl-C checkpoint)."""

    trainer: pl.Trainer
    checkpoint: ModelCheckpoint
    history: EpochHistory
    on_interrupt: InterruptCheckpoint
    log_dir: Path

    @classmethod
    def start(cls, config: TrainConfig, log_dir: Path) -> _FitRun:
        """The trainer of `config.trainer`, logging CSV and TensorBoard under log_dir."""
        t = config.trainer
        checkpoint = ModelCheckpoint(
            dirpath=log_dir / "checkpoints",
            filename="best",
            monitor="val_nll",
            mode="min",
            save_top_k=1,
            save_last=True,
        )
        history = EpochHistory()
        on_interrupt = InterruptCheckpoint(log_dir / "checkpoints")
        callbacks: list[Callback] = [
            EarlyStopping(
                monitor="val_nll", mode="min", patience=t.patience, min_delta=t.min_delta
            ),
            checkpoint,
            history,
            on_interrupt,
            *_progress_bar(t.progress_bar),
        ]
        trainer = pl.Trainer(
            accelerator=t.accelerator,
            strategy=t.strategy,
            devices=t.devices,
            num_nodes=t.num_nodes,
            precision=t.precision,  # type: ignore[arg-type]
            max_epochs=t.max_epochs,
            max_time=t.max_time,
            deterministic=t.deterministic,
            gradient_clip_val=config.optim.grad_clip,
            limit_train_batches=None if t.limit_train_batches == 1.0 else t.limit_train_batches,
            log_every_n_steps=t.log_every_n_steps,
            callbacks=callbacks,
            logger=[
                CSVLogger(log_dir, name="csv", version=""),
                TensorBoardLogger(log_dir, name="tensorboard", version=""),
            ],
            enable_progress_bar=t.progress_bar != "none",
            enable_model_summary=False,
            num_sanity_val_steps=0,
            default_root_dir=log_dir,
        )
        return cls(trainer, checkpoint, history, on_interrupt, log_dir)

    def fit(self, module: ForceMDNModule, dm: WindowDataModule, resume: Path | None) -> float:
        """Fit (from `resume` when given); the wall time [s]. TrainingInterrupted on Ctrl-C,
        naming the checkpoint kept to resume from (None when there is none)."""
        start = time.perf_counter()
        try:
            self.trainer.fit(module, datamodule=dm, ckpt_path=resume, weights_only=True)
        except SystemExit:
            if not self.trainer.interrupted:
                raise
            # Lightning turns Ctrl-C into sys.exit(1) after the hooks ran: resume from what is kept.
            last = Path(self.checkpoint.dirpath or self.log_dir / "checkpoints") / "last.ckpt"
            kept = self.on_interrupt.saved or (last if last.is_file() else None)
            raise TrainingInterrupted(kept) from None
        return time.perf_counter() - start

    def metrics(self, n_train: int, wall: float, member_eval: dict[str, Any]) -> dict[str, Any]:
        """The member card's `metrics`: best validation NLL, epochs, throughput, history and
        the validation figures of `evaluate_split`."""
        best = self.checkpoint.best_model_score
        epochs = self.trainer.current_epoch
        return {
            "best_val_nll_norm": float(best) if best is not None else None,
            "epochs": epochs,
            "global_steps": self.trainer.global_step,
            "wall_s": wall,
            "train_windows_per_s": n_train * max(epochs, 1) / max(wall, 1e-9),
            "history": self.history.rows,
            "validation": member_eval["members"][0]
            | {"split": member_eval["split"], "windows": member_eval["windows"]},
        }


def evaluate_mixture(mixture_path: Path, data_dir: Path, config: TrainConfig) -> dict[str, Any]:
    """Evaluate every member and the mixture on the dataset's validation split; write eval.json."""
    mixture = load_mixture(mixture_path)
    dataset = WindowDataset.open(data_dir)
    names = [Path(e.path).name for e in mixture.entries]
    val = dataset.split(config.data.val_split)
    report = evaluate_split(
        mixture.member_scorers(),
        mixture.weights,
        val,
        dataset.target_names,
        names,
        windows=window_indices(val, config.data.window_step, config.data.normal_only),
    )
    report["dataset"] = str(data_dir)
    atomic_write_json(mixture_path.parent / EVAL_FILE, report)
    return report


def train_new_mixture(
    config: TrainConfig, data_dir: Path, out: Path, resume: Path | None = None
) -> dict[str, Any] | None:
    """Train member-000 and write out/mixture.json (replacing out as a whole); rank 0 reports."""
    staging = resumable_staging_dir(out)
    rank_zero = launcher_is_rank_zero()
    if rank_zero:
        if resume is not None and _inside(resume, staging):
            shutil.rmtree(staging / "member-000", ignore_errors=True)  # resume what was kept
        else:
            shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True, exist_ok=True)
    try:
        result = train_member(
            config, data_dir, staging / "member-000", staging / "logs" / "member-000", resume=resume
        )
        if result is None:
            return None
        entries = data_share_weights([entry_for(staging, result.member_dir, result.data)])
        write_mixture(staging / MIXTURE_FILE, entries, "data_share")
        report = evaluate_mixture(staging / MIXTURE_FILE, data_dir, config)
        replace_dir(staging, out)
    except TrainingInterrupted as stop:
        if rank_zero and stop.checkpoint is None:  # nothing to resume from
            shutil.rmtree(staging, ignore_errors=True)
        raise  # else keep the staging folder: its checkpoint resumes the run
    except BaseException:
        if rank_zero:  # a failed run leaves neither out nor a half-written staging folder
            shutil.rmtree(staging, ignore_errors=True)
        raise
    return report


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path` lies under `folder` (both resolved)."""
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def _next_member_name(mixture_dir: Path, entries: list[MemberEntry]) -> str:
    taken = {Path(e.path).name for e in entries}
    i = len(entries)
    while f"member-{i:03d}" in taken or (mixture_dir / f"member-{i:03d}").exists():
        i += 1
    return f"member-{i:03d}"


def _check_same_channels(member_dir: Path, dataset: WindowDataset, use_command: bool) -> None:
    """A new member must read and predict the same channels with the same L as the mixture,
    and be conditioned on the same command channels (none, or the same list)."""
    card = read_card(member_dir)
    have = (
        tuple(c["name"] for c in card["inputs"]),
        tuple(c["name"] for c in card["targets"]),
        int(card["L"]),
    )
    new = (dataset.input_names, dataset.target_names, dataset.L)
    if have != new:
        raise ArtifactError(
            f"{dataset.root}: channels/L {new} differ from the mixture's members {have}"
        )
    have_cmd = command_names_of(card)
    new_cmd = dataset.command_names if use_command else ()
    if have_cmd != new_cmd:
        raise ArtifactError(
            f"{dataset.root}: the new member would be conditioned on command {list(new_cmd)}, "
            f"the mixture's members on {list(have_cmd)} (data.use_command: {use_command})"
        )


def add_member(
    mixture_path: Path,
    config: TrainConfig,
    data_dir: Path,
    weight: float | None = None,
    resume: Path | None = None,
) -> dict[str, Any] | None:
    """Train one more member on data_dir next to mixture.json; existing members stay untouched."""
    mixture_dir = mixture_path.parent
    weighting, entries = read_entries(mixture_path)
    if weighting == "given" and weight is None:
        raise ArtifactError(
            f"{mixture_path}: members have given weights; pass --weight for the new member"
        )
    for entry in entries:
        verify_entry(mixture_dir, entry)
    _check_same_channels(
        mixture_dir / entries[0].path, WindowDataset.open(data_dir), config.data.use_command
    )
    name = _next_member_name(mixture_dir, entries)
    log_dir = mixture_dir / "logs" / name
    if launcher_is_rank_zero() and not (resume is not None and _inside(resume, log_dir)):
        shutil.rmtree(log_dir, ignore_errors=True)  # kept when resuming from its checkpoint
    result = train_member(config, data_dir, mixture_dir / name, log_dir, resume=resume)
    if result is None:
        return None
    for entry in entries:  # nothing may have touched the old members while training
        verify_entry(mixture_dir, entry)
    new = [*entries, entry_for(mixture_dir, result.member_dir, result.data)]
    new_weighting: Weighting
    if weight is not None:
        new, new_weighting = with_given_weight(new, weight), "given"
    else:
        new, new_weighting = data_share_weights(new), "data_share"
    write_mixture(mixture_path, new, new_weighting)
    return evaluate_mixture(mixture_path, data_dir, config)


__all__ = [
    "TrainingError",
    "TrainingInterrupted",
    "add_member",
    "train_member",
    "train_new_mixture",
]
