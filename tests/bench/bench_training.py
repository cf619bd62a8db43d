"""Training benchmark on 10 minutes of 100 Hz synthetic data (force = known function + noise).

Prints (1) wall time and windows/s until the validation NLL plateaus with the default config,
through the real `train_member` path (target <= 3 min on 2 cores), and (2) the overhead of the
Lightning loop against a bare PyTorch loop on the same data, model and batches, measured side by
side in this run (target <= 15 %). Run: `.venv/bin/python tests/bench/bench_training.py`.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader

from pipeline.window_dataset import WindowDataset
from training.config import load_config
from training.data import WindowDataModule, WindowTensors, batch_as_is
from training.density import window_nll
from training.module import ForceMDNModule
from training.synthetic import write_synthetic_dataset
from training.train_run import train_member

REPO = Path(__file__).resolve().parents[2]
RATE_HZ = 100.0
TRAIN_S, VAL_S = 600, 120
PLATEAU_TOL = 0.5  # nats per window (0.025 per step) above the best validation NLL
OVERHEAD_EPOCHS = 2
OVERHEAD_REPS = 3


def plateau(history: list[dict[str, float]]) -> dict[str, float]:
    """First validation run within PLATEAU_TOL of the best one."""
    best = min(r["val_nll"] for r in history)
    return next(r for r in history if r["val_nll"] <= best + PLATEAU_TOL)


def bare_loop(
    module: ForceMDNModule,
    train: WindowTensors,
    val: WindowTensors,
    batch: int,
    epochs: int,
    clip: float | None,
    seed: int,
) -> tuple[float, float]:
    """(wall, CPU) seconds for `epochs` epochs of plain PyTorch: Adam, clipping, validation."""
    opt = module.configure_optimizers()
    gen = torch.Generator().manual_seed(seed)
    loader = DataLoader(
        train, batch_size=batch, shuffle=True, generator=gen, collate_fn=batch_as_is
    )
    val_loader = DataLoader(val, batch_size=max(batch, 1024), collate_fn=batch_as_is)
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(epochs):
        module.train()
        for v, f in loader:
            opt.zero_grad()
            loss = window_nll(module.model(v), f)
            loss.backward()  # type: ignore[no-untyped-call]
            if clip is not None:
                torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
            opt.step()
        module.eval()
        with torch.no_grad():
            total = sum(float(window_nll(module.model(v), f)) * len(v) for v, f in val_loader)
        assert total == total  # a finite, used value
    return time.perf_counter() - start, time.process_time() - cpu


def lightning_loop(
    module: ForceMDNModule, dm: WindowDataModule, epochs: int, clip: float | None, log_dir: Path
) -> tuple[float, float]:
    """(wall, CPU) seconds of Trainer.fit over `epochs` epochs, loggers and checkpoints on."""
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=epochs,
        gradient_clip_val=clip,
        deterministic=True,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=50,
        logger=[CSVLogger(log_dir, name="csv"), TensorBoardLogger(log_dir, name="tb")],
        callbacks=[ModelCheckpoint(dirpath=log_dir / "ckpt", monitor="val_nll", save_last=True)],
    )
    start, cpu = time.perf_counter(), time.process_time()
    trainer.fit(module, datamodule=dm)
    return time.perf_counter() - start, time.process_time() - cpu


def main() -> None:
    cfg = load_config(REPO / "training" / "configs" / "default.yaml")
    cfg = dataclasses.replace(
        cfg,
        trainer=dataclasses.replace(
            cfg.trainer, progress_bar="none", max_epochs=60, max_time="00:00:03:00"
        ),
    )
    torch.set_num_threads(cfg.trainer.torch_threads or torch.get_num_threads())
    print(f"torch threads: {torch.get_num_threads()}, model: {cfg.model}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = write_synthetic_dataset(root / "ds", int(TRAIN_S * RATE_HZ), int(VAL_S * RATE_HZ))
        n_train = len(WindowDataset.open(data).split("train"))
        print(
            f"data: {TRAIN_S / 60:.0f} min train + {VAL_S / 60:.0f} min val at 100 Hz, "
            f"{n_train} training windows (L=20)"
        )

        result = train_member(cfg, data, root / "member", root / "logs")
        assert result is not None
        m = result.card["metrics"]
        hist = m["history"]
        p = plateau(hist)
        epochs_to_plateau = int(p["epoch"]) + 1
        print(
            f"[plateau] val NLL/window: first {hist[0]['val_nll']:.2f}, best "
            f"{min(r['val_nll'] for r in hist):.2f} (normalised units), plateau (best + "
            f"{PLATEAU_TOL}) at epoch {epochs_to_plateau}"
        )
        print(
            f"[plateau] wall to plateau {p['wall_s']:.1f} s (target <= 180 s), "
            f"{n_train * epochs_to_plateau / p['wall_s']:.0f} windows/s; whole fit "
            f"{m['wall_s']:.1f} s for {m['epochs']} epochs ({m['train_windows_per_s']:.0f} "
            f"windows/s, early stopping patience {cfg.trainer.patience})"
        )
        val = result.card["metrics"]["validation"]
        cov = ", ".join(f"{k} {100 * v:.2f}%" for k, v in val["coverage_3std"].items())
        print(f"[plateau] raw-unit val NLL/step {val['nll_step']:.4f}; inside +/-3 std: {cov}")

        dataset = WindowDataset.open(data)
        dm = WindowDataModule(dataset, cfg.data, seed=0)
        dm.setup("fit")
        assert dm.train_data is not None and dm.val_data is not None
        times: dict[str, list[tuple[float, float]]] = {"bare": [], "lightning": []}
        for rep in range(OVERHEAD_REPS):
            for kind in ("bare", "lightning"):
                pl.seed_everything(rep, verbose=False)
                module = ForceMDNModule(
                    dataclasses.asdict(cfg.model), dm.input_dim, dm.target_dim, lr=cfg.optim.lr
                )
                if kind == "bare":
                    t = bare_loop(
                        module,
                        dm.train_data,
                        dm.val_data,
                        cfg.data.batch_size,
                        OVERHEAD_EPOCHS,
                        cfg.optim.grad_clip,
                        rep,
                    )
                else:
                    t = lightning_loop(
                        module, dm, OVERHEAD_EPOCHS, cfg.optim.grad_clip, root / f"lt{rep}"
                    )
                times[kind].append(t)
        for i, what in ((0, "wall"), (1, "CPU")):
            bare = min(t[i] for t in times["bare"])
            light = min(t[i] for t in times["lightning"])
            runs = {k: [round(t[i], 2) for t in v] for k, v in times.items()}
            print(
                f"[overhead] {what} time, {OVERHEAD_EPOCHS} epochs, best of {OVERHEAD_REPS} "
                f"alternating runs: bare PyTorch {bare:.2f} s, Lightning {light:.2f} s -> overhead "
                f"{100 * (light / bare - 1):+.1f} % (target <= 15 %); runs {runs}"
            )


if __name__ == "__main__":
    main()
