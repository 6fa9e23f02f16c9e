"""Training BerryNet on a YOLO dataset: seeded, with a progress bar, checkpoints and resume."""

from __future__ import annotations

import copy
import json
import math
import random
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from tqdm import tqdm

from perception.data import Sample, augment, ignore_weights, load_dataset, make_targets
from perception.model import MAX_LOG_SIZE, BerryNet, build_model, focal_loss, model_for


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 14
    batch_size: int = 24
    lr: float = 3e-3
    weight_decay: float = 1e-4
    input_size: tuple[int, int] = (192, 160)
    """Training crops; the network is fully convolutional and runs at the camera's own resolution."""
    seed: int = 0
    threads: int = 2
    size_weight: float = 0.1
    offset_weight: float = 1.0
    box_iou_weight: float = 0.0
    """Weight of a GIoU loss on the decoded box at each centre cell, beside the L1 terms on size and offset: it
    pays for the overlap AP50 counts, so a small box a pixel off costs as much as a large box a few pixels off."""
    offset_relative: float = 0.0
    """When above 0, the offset error at each cell is divided by the box's size in cells over this many (clipped
    to 0.5-4 times), so that a small box a pixel off costs about what a large box a few pixels off does (IoU
    sees it so); 0: the same weight for every box."""
    zoom_prob: float = 0.0
    """Share of training crops enlarged around one fruit (50-150 px across): close-ups and photos."""
    reg_radius: int = 0
    """Cells around each centre that also learn its box, weighted by the heatmap's Gaussian (0: the centre only)."""
    native_prob: float = 0.0
    """Share of the other crops kept at the image's own scale (0.8-1.25x) instead of mostly shrunk (0.3-1.25x)."""
    arch: str = "small"
    """One of ``perception.model.ARCHITECTURES``; fine-tuning keeps the architecture of the ``init`` weights."""
    max_minutes: float | None = None
    """Stop (after a finished epoch, with a checkpoint) once this much wall time has passed."""
    ema_decay: float = 0.0
    """When above 0, the written weights are an exponential moving average of the weights over the steps (batch-norm
    statistics included), its decay ramped up as ``min(decay, (1 + n) / (10 + n))`` after ``n`` steps; 0: the last
    step's weights."""


def _batch(samples: list[Sample], cfg: TrainConfig, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
    imgs, heats, whs, offs, masks, neg_weights = [], [], [], [], [], []
    for s in samples:
        img, boxes, classes, ignore = augment(s, cfg.input_size, rng, cfg.zoom_prob, cfg.native_prob)
        heat, wh, off, mask = make_targets(boxes, classes, cfg.input_size, cfg.reg_radius)
        imgs.append(img.transpose(2, 0, 1))
        heats.append(heat)
        whs.append(wh)
        offs.append(off)
        masks.append(mask)
        neg_weights.append(ignore_weights(ignore, cfg.input_size))
    x = torch.from_numpy(np.stack(imgs)).float().div_(255.0)
    return x, *(torch.from_numpy(np.stack(a)) for a in (heats, whs, offs, masks, neg_weights))


def _batches(
    samples: list[Sample], order: NDArray[np.int64], steps: int, cfg: TrainConfig, rng: np.random.Generator
) -> Iterator[tuple[torch.Tensor, ...]]:
    """The epoch's ``steps`` batches in ``order``, each built in a worker thread while the one before it trains.
    One thread builds them in turn from the same ``rng``, so they are the very batches a plain loop would build;
    augmentation is mostly OpenCV and NumPy, which let the training step run meanwhile."""

    def build(step: int) -> tuple[torch.Tensor, ...]:
        return _batch([samples[i] for i in order[step * cfg.batch_size : (step + 1) * cfg.batch_size]], cfg, rng)

    with ThreadPoolExecutor(max_workers=1) as pool:
        ahead = pool.submit(build, 0) if steps else None
        for step in range(steps):
            assert ahead is not None
            batch = ahead.result()
            ahead = pool.submit(build, step + 1) if step + 1 < steps else None
            yield batch


def loss_terms(
    model: BerryNet, batch: tuple[torch.Tensor, ...], cfg: TrainConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    x, heat, wh, off, mask, neg_weight = batch
    p_heat, p_wh, p_off = model(x)
    l_heat = focal_loss(p_heat, heat, neg_weight)
    m = mask.unsqueeze(1)
    n = mask.sum().clamp(min=1.0)
    l_wh = (F.l1_loss(p_wh, wh, reduction="none") * m).sum() / n
    l_off_cells = F.l1_loss(p_off, off, reduction="none")
    if cfg.offset_relative > 0:
        l_off_cells = l_off_cells * (cfg.offset_relative * torch.exp(-wh)).clamp(0.5, 4.0)
    l_off = (l_off_cells * m).sum() / n
    total = l_heat + cfg.size_weight * l_wh * 10 + cfg.offset_weight * l_off
    terms = {"heat": l_heat.item(), "size": l_wh.item(), "offset": l_off.item()}
    if cfg.box_iou_weight > 0:
        l_box = (giou_loss(p_wh, p_off, wh, off) * mask).sum() / n
        total = total + cfg.box_iou_weight * l_box
        terms["box"] = l_box.item()
    return total, terms


def giou_loss(p_wh: torch.Tensor, p_off: torch.Tensor, wh: torch.Tensor, off: torch.Tensor) -> torch.Tensor:
    """1 - GIoU per cell (B, H, W) between the boxes that log-size and offset maps (B, 2, H, W) describe about
    each cell; only the centre cells' values mean anything."""

    def corners(s: torch.Tensor, o: torch.Tensor) -> tuple[torch.Tensor, ...]:
        half = torch.exp(s.clamp(max=MAX_LOG_SIZE)) / 2
        return o[:, 0] - half[:, 0], o[:, 1] - half[:, 1], o[:, 0] + half[:, 0], o[:, 1] + half[:, 1]

    ax1, ay1, ax2, ay2 = corners(p_wh, p_off)
    bx1, by1, bx2, by2 = corners(wh, off)
    inter = (torch.min(ax2, bx2) - torch.max(ax1, bx1)).clamp(min=0) * (
        torch.min(ay2, by2) - torch.max(ay1, by1)
    ).clamp(min=0)
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
    hull = (torch.max(ax2, bx2) - torch.min(ax1, bx1)) * (torch.max(ay2, by2) - torch.min(ay1, by1))
    iou = inter / union.clamp(min=1e-9)
    return 1.0 - (iou - (hull - union) / hull.clamp(min=1e-9))


def train(
    data_dirs: list[Path],
    out: Path,
    cfg: TrainConfig = TrainConfig(),
    init: Path | None = None,
    class_map: dict[int, int] | None = None,
    progress: bool = True,
) -> Path:
    """Train and write the weights to ``out``; a checkpoint beside it (``out``.ckpt) makes runs resumable."""
    torch.set_num_threads(cfg.threads)
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    samples: list[Sample] = []
    for d in data_dirs:
        samples += load_dataset(d, class_map=class_map)
    if not samples:
        raise ValueError(f"no images found under {', '.join(str(d / 'images') for d in data_dirs)}")
    init_state = None
    if init is not None:
        init_state, init_meta = load_weights(init)
        cfg = replace(cfg, arch=init_meta.get("arch", "small"))
        model = model_for(init_meta)
    else:
        model = build_model(cfg.arch)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, len(samples) // cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch
    ckpt_path = out.with_suffix(out.suffix + ".ckpt")
    start_epoch = 0
    history: list[dict[str, float]] = []
    if ckpt_path.is_file():
        ckpt = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch = int(ckpt["epoch"])
        history = ckpt.get("history", [])
        if progress:
            print(f"resuming from {ckpt_path} at epoch {start_epoch}")
    elif init_state is not None:
        model.load_state_dict(init_state)
    ema = _Ema(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    if ema is not None and ckpt_path.is_file():
        ema.load(ckpt)
    t_start = time.monotonic()
    for epoch in range(start_epoch, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(samples))
        model.train()
        sums: dict[str, float] = {"loss": 0.0}  # and each term ``loss_terms`` reports
        bar = tqdm(
            _batches(samples, order, steps_per_epoch, cfg, rng), total=steps_per_epoch,
            desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress, unit="batch",
        )  # fmt: skip
        for step, batch in enumerate(bar):
            global_step = epoch * steps_per_epoch + step
            lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * global_step / total_steps))
            warm = min(1.0, (global_step + 1) / 100)
            for g in opt.param_groups:
                g["lr"] = lr * warm
            loss, terms = loss_terms(model, batch, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            if ema is not None:
                ema.update(model)
            sums["loss"] += loss.item()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(loss=f"{sums['loss'] / (step + 1):.3f}", lr=f"{lr:.1e}")
        history.append({k: v / steps_per_epoch for k, v in sums.items()} | {"epoch": epoch + 1})
        save_weights(
            model if ema is None else ema.model,
            out,
            {
                "arch": cfg.arch,
                "layers": model.layers,
                "config": asdict(cfg),
                "history": history,
                "images": len(samples),
            },
        )
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                    "history": history} | ({} if ema is None else ema.state()), ckpt_path)  # fmt: skip
        if cfg.max_minutes is not None and (time.monotonic() - t_start) / 60 > cfg.max_minutes:
            if progress:
                print(f"stopping after epoch {epoch + 1}: {cfg.max_minutes} min budget spent (resume to continue)")
            break
    return out


class _Ema:
    """A moving average of a model's state, updated after every optimiser step (see ``TrainConfig.ema_decay``)."""

    def __init__(self, model: BerryNet, decay: float) -> None:
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def update(self, model: BerryNet) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        live = model.state_dict()
        for k, v in self.model.state_dict().items():
            if v.is_floating_point():
                v.mul_(d).add_(live[k].detach(), alpha=1 - d)
            else:
                v.copy_(live[k])

    def state(self) -> dict:
        return {"ema": self.model.state_dict(), "ema_updates": self.updates}

    def load(self, ckpt: dict) -> None:
        if "ema" not in ckpt:
            raise ValueError("the checkpoint was written without --ema: resume it without --ema, or start afresh")
        self.model.load_state_dict(ckpt["ema"])
        self.updates = int(ckpt["ema_updates"])


def save_weights(model: BerryNet, path: Path, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()}
    torch.save({"format": "berrynet-v1", "state_dict": state, "meta": meta}, path)
    path.with_suffix(".json").write_text(json.dumps(meta, indent=1))


def load_weights(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    if not Path(path).is_file():
        raise FileNotFoundError(f"no detector weights at {path}; train some with `detect2grasp detector train`")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != "berrynet-v1":
        raise ValueError(f"{path} is not a BerryNet weights file")
    state = {k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
    return state, blob.get("meta", {})
