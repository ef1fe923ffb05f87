"""Behavior-cloning trainer: dataset folder -> run folder (policy.pt, metrics, plots, split, config).

``train(TrainConfig(...), dataset, out_dir) -> RunResult`` is the whole of ``edge-train``; the CLI
only parses flags into a TrainConfig. Batching is done on an in-memory uint8 tensor with a seeded
generator (no DataLoader workers), so the same seed and data give the same run on the same machine.
"""
from __future__ import annotations

import copy
import csv
import io
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
import torch.nn.functional as F

from edgebc.runtime.actions import ACTIONS, NUM_ACTIONS
from edgebc.runtime.atomic import atomic_write_json, atomic_write_text, staged_dir
from edgebc.runtime.cli import config_problems, float_in, int_in, progress
from edgebc.runtime.errors import DatasetError, EdgeBCError
from edgebc.runtime.imagespec import ImageSpec
from edgebc.runtime.outputs import check_output_dir

from .augment import AugmentConfig, augment_batch
from .backbones import load_backbone_weights
from .checkpoint import RUN_OUTPUT, XGB_HEAD, load_checkpoint, save_checkpoint
from .data import SPLITS, load_training_data, make_split
from .inference import batched, count_params, xgb_predict
from .metrics import classification_metrics, markdown_table, plot_confusion, plot_curve
from .model import PolicyNet

HEADS = ("mlp", "xgboost")


class TrainError(EdgeBCError):
    """A training run cannot start or finish as configured (bad option, incompatible --init, ...)."""


@dataclass
class XGBConfig:
    """The tree head stays small so it predicts in tens of microseconds per frame once compiled."""

    max_depth: int = field(default=4, metadata={"flag": "--xgb-depth", "help": "", "range": int_in(1, 16)})
    n_estimators: int = field(default=150, metadata={"flag": "--xgb-rounds", "help": "", "range": int_in(1, 10_000)})
    learning_rate: float = field(default=0.3, metadata={"range": float_in(0, 1, lo_open=True)})
    early_stopping_rounds: int = field(default=15, metadata={"range": int_in(1, 10_000)})
    subsample: float = field(default=1.0, metadata={"range": float_in(0, 1, lo_open=True)})
    min_child_weight: float = field(default=1.0, metadata={"range": float_in(0)})


def _backbones():
    from .backbones import backbone_names

    return backbone_names()


# Each field with "help" is an edge-train flag (see edgebc.runtime.cli.add_config_flags); "range" and
# "choices" hold for a flag and a --config file alike.
@dataclass
class TrainConfig:
    backbone: str = field(default="edgecnn", metadata={"help": "", "choices": _backbones})
    backbone_kwargs: dict = field(default_factory=dict)
    input_size: int | None = field(default=None, metadata={
        "help": "reference backbones' input size (default 224)", "range": int_in(16, 1024)})
    hidden: int | None = field(default=None, metadata={
        "help": "MLP head width (default: the backbone's; 64 edgecnn, 512 reference)", "range": int_in(1, 8192)})
    dropout: float = field(default=0.1, metadata={"help": "", "range": float_in(0, 1, hi_open=True)})
    head: str = field(default="mlp", metadata={
        "help": "xgboost: trees on the trained backbone's frozen embeddings", "choices": HEADS})
    epochs: int = field(default=12, metadata={
        "help": "0 = no end-to-end training (frozen --weights/--init backbone)", "range": int_in(0, 10_000)})
    batch_size: int = field(default=128, metadata={"help": "", "range": int_in(2, 65_536)})
    lr: float = field(default=3e-3, metadata={
        "help": "peak learning rate (one-cycle schedule, AdamW)", "range": float_in(0, 10, lo_open=True)})
    weight_decay: float = field(default=1e-4, metadata={"help": "", "range": float_in(0, 10)})
    seed: int = field(default=0, metadata={"help": "", "range": int_in(0, 2**31 - 1)})
    threads: int | None = field(default=None, metadata={
        "help": "torch/xgboost threads (default: torch's)", "range": int_in(1, 1024)})
    patience: int = field(default=4, metadata={
        "help": "early stopping: epochs without a better val loss", "range": int_in(1, 10_000)})
    split: str = field(default="route", metadata={
        "help": "route: hold out whole episodes; random: stratified 75/15/10 frames", "choices": SPLITS})
    val_frac: float = field(default=0.15, metadata={"range": float_in(0, 1, lo_open=True, hi_open=True)})
    test_frac: float = field(default=0.10, metadata={"range": float_in(0, 1, lo_open=True, hi_open=True)})
    loss: str = field(default="ce", metadata={"help": "", "choices": lambda: sorted(LOSSES)})
    focal_gamma: float = field(default=2.0, metadata={"help": "", "range": float_in(0, 10)})
    label_smoothing: float = field(default=0.0, metadata={"help": "", "range": float_in(0, 1, hi_open=True)})
    class_weights: str = field(default="none", metadata={"help": "", "choices": ("none", "balanced")})
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    weights: str | None = field(default=None, metadata={
        "help": "local backbone state dict (.pt); nothing is downloaded"})
    init: str | None = field(default=None, metadata={
        "help": "warm start from a trained run's weights (run folder or policy.pt); the backbone and image spec "
        "must match (default --backbone: the run's)"})
    xgb: XGBConfig = field(default_factory=XGBConfig)
    images_dir: str | None = field(default=None, metadata={
        "help": "image folder for a reference CSV (default: beside the CSV)"})
    eval_batch_size: int = field(default=512, metadata={"range": int_in(1, 65_536)})

    def validate(self) -> None:
        problems = config_problems(self)
        if problems:
            raise TrainError(f"bad training config: {'; '.join(problems)}")
        if self.epochs == 0 and self.head == "mlp" and not self.init:
            raise TrainError(
                "--epochs 0 trains nothing with an MLP head: give --epochs, --init CKPT, or --head xgboost"
            )
        if self.val_frac + self.test_frac >= 1:
            raise TrainError("val and test fractions must sum to less than 1")
        if not isinstance(self.backbone_kwargs, dict):
            raise TrainError(f"backbone_kwargs must be an object, got {self.backbone_kwargs!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        d["augment"] = AugmentConfig(**d.get("augment", {}))
        d["xgb"] = XGBConfig(**d.get("xgb", {}))
        return cls(**d)


@dataclass
class RunResult:
    out_dir: Path
    checkpoint: Path
    metrics: dict


# --- losses: name -> (logits, targets, class weights | None, config) -> scalar ---


def _ce(logits, y, w, cfg):
    return F.cross_entropy(logits, y, weight=w, label_smoothing=cfg.label_smoothing)


def _focal(logits, y, w, cfg):
    """Focal loss (Lin et al.): down-weights frames the model already gets right."""
    logp = F.log_softmax(logits, 1)
    ce = F.nll_loss(logp, y, weight=w, reduction="none")
    pt = logp.gather(1, y[:, None]).squeeze(1).exp()
    return ((1 - pt) ** cfg.focal_gamma * ce).mean()


LOSSES = {"ce": _ce, "focal": _focal}


class _Log:
    """Run log: printed to stderr and kept for train.log in the run folder."""

    def __init__(self, verbose: bool):
        self.verbose = verbose
        self.lines: list[str] = []

    def __call__(self, msg: str) -> None:
        self.lines.append(f"{time.strftime('%H:%M:%S')} {msg}")
        if self.verbose:
            print(f"edge-train: {msg}", file=sys.stderr, flush=True)


def model_mflops(model: PolicyNet, spec: ImageSpec) -> float:
    """Floating-point operations of one frame's forward pass (multiply-add = 2), in millions."""
    from torch.utils.flop_counter import FlopCounterMode

    was = model.training
    model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(torch.zeros(1, 1, spec.height, spec.width))
    model.train(was)
    return round(fc.get_total_flops() / 1e6, 3)


def _image_spec(ds) -> ImageSpec:
    h, w = ds.images.shape[1:]
    spec = ds.meta.get("image_spec")
    if isinstance(spec, dict):
        s = ImageSpec.from_dict(spec)
        if s.shape == (h, w):
            return s
    return ImageSpec(height=int(h), width=int(w))


def _localizer(meta: dict) -> dict:
    """The checkpoint's ``localizer``: the map matcher that drew the dataset's images (edge-collect records it
    under ``perturbations``), which edge-export writes into the bundle manifest, so that a device localizes as the
    training data was localized. Nothing where the images were drawn from the true pose or another localizer."""
    rec = (meta.get("perturbations") or {}).get("localizer") if isinstance(meta, dict) else None
    return {"localizer": rec} if isinstance(rec, dict) else {}


def _dataset_has_tracks(dataset) -> bool:
    """Whether a dataset folder's meta.json says its images carry the perceived-tracks layer (False if unreadable:
    loading the data reports that properly)."""
    import json

    try:
        spec = json.loads((Path(dataset) / "meta.json").read_text()).get("image_spec") or {}
    except (OSError, ValueError, TypeError, AttributeError):
        return False
    return bool(isinstance(spec, dict) and spec.get("tracks"))


def _build_model(cfg: TrainConfig, dataset=None) -> tuple[PolicyNet, dict | None, str, ImageSpec | None]:
    """The model, its pretrained-weights record (None = from scratch), a log line saying which, and (for a
    warm start) the image spec the ``--init`` run was trained on."""
    if cfg.init:
        ck = load_checkpoint(cfg.init)
        _check_warm_start(cfg, ck)
        return (
            ck.model.train(),
            ck.meta.get("pretrained"),
            f"warm start from checkpoint {ck.path} ({ck.model.config['backbone']})",
            ck.image_spec,
        )
    kwargs = dict(cfg.backbone_kwargs)
    if cfg.backbone == "edgecnn" and "track_plane" not in kwargs and _dataset_has_tracks(dataset):
        kwargs["track_plane"] = True  # the tracks layer gets its own input plane (see backbones.track_planes)
    if cfg.input_size is not None:
        if cfg.backbone == "edgecnn":
            raise TrainError("--input-size is for the reference backbones; edgecnn runs at the dataset's image size")
        kwargs["input_size"] = cfg.input_size
    model = PolicyNet(cfg.backbone, kwargs, hidden=cfg.hidden, dropout=cfg.dropout)
    if cfg.weights:
        info = load_backbone_weights(model.backbone, cfg.weights)
        ignored = f" (ignored {len(info['ignored_keys'])} classifier keys)" if info["ignored_keys"] else ""
        return model, info, f"backbone weights loaded from {cfg.weights}{ignored}", None
    return model, None, f"backbone {cfg.backbone}: no --weights given, training from scratch (pretrained: null)", None


def _check_warm_start(cfg: TrainConfig, ck) -> None:
    """A warm start continues the --init run's own network: a model option that asks for another one is refused,
    not silently ignored."""
    saved = ck.model.config
    if cfg.weights:
        raise TrainError("give --init (a trained run) or --weights (backbone weights), not both")
    if cfg.backbone != saved["backbone"]:
        raise TrainError(
            f"--init {cfg.init} is a {saved['backbone']} run but the backbone asked for is {cfg.backbone}; "
            f"pass --backbone {saved['backbone']} (or no --backbone) to warm start from it"
        )
    if cfg.hidden is not None and cfg.hidden != saved["hidden"]:
        raise TrainError(f"--init {cfg.init} has an MLP head {saved['hidden']} wide, not --hidden {cfg.hidden}")
    if cfg.input_size is not None and cfg.input_size != saved["backbone_kwargs"].get("input_size"):
        raise TrainError(f"--init {cfg.init} was not built with --input-size {cfg.input_size}")


def init_backbone(path: str | os.PathLike) -> str:
    """The backbone of a trained run (``edge-train --init``'s default ``--backbone``)."""
    return load_checkpoint(path).model.config["backbone"]


def _fit(
    model: PolicyNet,
    X: torch.Tensor,
    y: torch.Tensor,
    tr: np.ndarray,
    va: np.ndarray,
    cfg: TrainConfig,
    gen: torch.Generator,
    log: _Log,
) -> tuple[list[dict], int]:
    """Train end to end with early stopping on validation loss; leaves the best weights in ``model``."""
    loss_fn = LOSSES[cfg.loss]
    w = None
    if cfg.class_weights == "balanced":
        counts = torch.bincount(y[torch.as_tensor(tr)], minlength=NUM_ACTIONS).float()
        w = torch.where(counts > 0, counts.sum() / (NUM_ACTIONS * counts.clamp(min=1)), torch.zeros(()))
    steps = max(1, math.ceil(len(tr) / cfg.batch_size))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    # OneCycleLR divides by its warm-up length (0.2 * total - 1 steps), zero below 10 steps: a tiny run
    # (one epoch of a few batches) gets a 10-step cycle it stops short of rather than a ZeroDivisionError.
    total = max(cfg.epochs * steps, 10)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=total, pct_start=0.2)
    rows, best, best_state, best_epoch, stale = [], math.inf, None, 0, 0
    yv = y[torch.as_tensor(va)]
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        perm = torch.as_tensor(tr)[torch.randperm(len(tr), generator=gen)]
        tot_loss, tot_ok, seen = 0.0, 0, 0
        bar = progress(range(steps), desc=f"epoch {epoch}/{cfg.epochs}")
        for s in bar:
            bi = perm[s * cfg.batch_size : (s + 1) * cfg.batch_size]
            if len(bi) < 2:  # BatchNorm cannot train on one frame
                continue
            xb, yb = augment_batch(X[bi].float().unsqueeze(1), y[bi], cfg.augment, gen)
            logits = model(xb)
            loss = loss_fn(logits, yb, w, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            tot_loss += float(loss.detach()) * len(bi)
            tot_ok += int((logits.argmax(1) == yb).sum())
            seen += len(bi)
            bar.set_postfix(loss=f"{tot_loss / seen:.4f}", acc=f"{tot_ok / seen:.3f}")
        bar.close()
        model.eval()
        lv = batched(model, X, va, cfg.eval_batch_size)
        val_loss = float(F.cross_entropy(lv, yv))
        val_acc = float((lv.argmax(1) == yv).float().mean())
        rows.append(
            {
                "epoch": epoch,
                "train_loss": tot_loss / max(seen, 1),
                "train_acc": tot_ok / max(seen, 1),
                "val_loss": val_loss,
                "val_acc": val_acc,
                "lr": sched.get_last_lr()[0],
            }
        )
        log(
            f"epoch {epoch}: train loss {rows[-1]['train_loss']:.4f} acc {rows[-1]['train_acc']:.4f} | val loss "
            f"{val_loss:.4f} acc {val_acc:.4f}"
        )
        if val_loss < best - 1e-6:
            best, best_state, best_epoch, stale = val_loss, copy.deepcopy(model.state_dict()), epoch, 0
        else:
            stale += 1
            if stale >= cfg.patience:
                log(f"early stop: no better val loss for {cfg.patience} epochs (best epoch {best_epoch})")
                break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return rows, best_epoch


def _fit_xgb(emb: dict[str, np.ndarray], y: dict[str, np.ndarray], cfg: TrainConfig, threads: int, log: _Log):
    """XGBoost (hist, multi:softprob) on frozen embeddings, early-stopped on the validation frames."""
    import xgboost as xgb

    x = cfg.xgb
    params = {
        "objective": "multi:softprob",
        "num_class": NUM_ACTIONS,
        "tree_method": "hist",
        "max_depth": x.max_depth,
        "eta": x.learning_rate,
        "subsample": x.subsample,
        "min_child_weight": x.min_child_weight,
        "eval_metric": "mlogloss",
        "nthread": threads,
        "seed": cfg.seed,
    }
    dtr = xgb.DMatrix(emb["train"], label=y["train"])
    dva = xgb.DMatrix(emb["val"], label=y["val"])
    booster = xgb.train(
        params,
        dtr,
        num_boost_round=x.n_estimators,
        evals=[(dva, "val")],
        early_stopping_rounds=x.early_stopping_rounds,
        verbose_eval=False,
    )
    best = int(getattr(booster, "best_iteration", x.n_estimators - 1))
    booster = booster[: best + 1]  # keep only the trees up to the best round: smaller and faster to compile
    log(f"xgboost head: {best + 1} rounds of depth <= {x.max_depth} on {emb['train'].shape[1]}-d embeddings")
    return booster


def train(
    cfg: TrainConfig, dataset: str | os.PathLike, out_dir: str | os.PathLike, *, verbose: bool = True,
    force: bool = False, inputs: Iterable[str | os.PathLike | None] = (),
) -> RunResult:
    """Train a policy on ``dataset`` and write the run folder ``out_dir`` atomically (all or nothing).

    ``out_dir`` is replaced only if it is empty or an earlier run (``force``: any folder), and never when it is,
    holds or lies in an input: the dataset, the images, the weights, the run it starts from, or one of ``inputs``.
    Sets torch's thread count and deterministic mode for the run and restores both afterwards.
    """
    cfg.validate()
    check_output_dir(out_dir, RUN_OUTPUT, inputs=[dataset, cfg.images_dir, cfg.weights, cfg.init, *inputs],
                     force=force)
    threads_before, det_before = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        return _train(cfg, dataset, out_dir, verbose)
    finally:
        torch.set_num_threads(threads_before)
        torch.use_deterministic_algorithms(det_before)


def _train(cfg: TrainConfig, dataset, out_dir, verbose: bool) -> RunResult:
    t0 = time.perf_counter()
    log = _Log(verbose)
    threads = cfg.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    gen = torch.Generator().manual_seed(cfg.seed)

    # The model first: a bad --weights/--init fails before minutes of data loading.
    model, pretrained, model_note, init_spec = _build_model(cfg, dataset)
    ds = load_training_data(dataset, cfg.images_dir, progress=verbose)
    spec = _image_spec(ds)
    if init_spec is not None and init_spec != spec:
        raise TrainError(
            f"{dataset} holds {spec.height}x{spec.width} {spec.view} path images ({spec.n_waypoints} waypoints) but "
            f"--init {cfg.init} was trained on {init_spec.height}x{init_spec.width} {init_spec.view} "
            f"({init_spec.n_waypoints}); a warm start needs data of the run's own image spec"
        )
    size_problem = getattr(model.backbone, "size_problem", None)
    if size_problem is not None and (problem := size_problem(spec.height, spec.width)):
        raise TrainError(f"{dataset}: {problem}")
    split = make_split(ds, cfg.split, cfg.seed, cfg.val_frac, cfg.test_frac)
    log(
        f"dataset {dataset}: {len(ds)} frames {spec.height}x{spec.width}, classes {ds.class_counts()}; "
        f"{cfg.split} split train/val/test = {len(split.train)}/{len(split.val)}/{len(split.test)}"
    )
    if cfg.split == "route" and "episode" not in ds.context:
        log("note: the dataset has no episode column, so the route split holds out single frames")
    if len(set(ds.actions[split.train].tolist())) < 2:
        raise DatasetError(f"{dataset}: the training split holds fewer than two actions; collect more varied data")
    data_hash = ds.content_hash()
    log(model_note)
    X = torch.from_numpy(ds.images)
    y = torch.from_numpy(ds.actions)
    if cfg.epochs == 0 and not (cfg.init or cfg.weights):
        log("warning: --epochs 0 without --init or --weights: the head is fitted on a randomly initialised backbone")
    rows, best_epoch = _fit(model, X, y, split.train, split.val, cfg, gen, log) if cfg.epochs > 0 else ([], 0)
    model.eval()

    parts = {"train": split.train, "val": split.val, "test": split.test}
    logits = {k: batched(model, X, idx, cfg.eval_batch_size) for k, idx in parts.items()}
    metrics = {k: classification_metrics(ds.actions[idx], logits[k].argmax(1).numpy()) for k, idx in parts.items()}
    booster = None
    if cfg.head == "xgboost":
        emb = {k: batched(model.embed, X, idx, cfg.eval_batch_size).numpy() for k, idx in parts.items()}
        yk = {k: ds.actions[idx] for k, idx in parts.items()}
        booster = _fit_xgb(emb, yk, cfg, threads, log)
        mlp_metrics = metrics
        metrics = {k: classification_metrics(yk[k], xgb_predict(booster, emb[k]).argmax(1)) for k in parts}
        metrics["mlp_head"] = {
            k: {"accuracy": m["accuracy"], "weighted_f1": m["weighted"]["f1"]} for k, m in mlp_metrics.items()
        }

    wall = time.perf_counter() - t0
    summary = {
        "backbone": model.config["backbone"],
        "head": cfg.head,
        "pretrained": pretrained,
        "params": count_params(model),
        "mflops": model_mflops(model, spec),
        "wall_time_s": round(wall, 2),
        "data_hash": data_hash,
        "dataset": str(dataset),
        "frames": len(ds),
        "split": cfg.split,
        "epochs_run": len(rows),
        "best_epoch": best_epoch,
        "threads": threads,
        "seed": cfg.seed,
        "classes": list(ACTIONS),
        "torch": torch.__version__,
    }
    metrics = {**metrics, **summary}
    log(
        f"test: accuracy {metrics['test']['accuracy']:.4f}, weighted F1 {metrics['test']['weighted']['f1']:.4f} "
        f"({wall:.1f}s)"
    )

    out_dir = Path(out_dir)
    with staged_dir(out_dir) as tmp:
        ckpt = save_checkpoint(
            tmp / "policy.pt",
            model,
            spec,
            head=cfg.head,
            train_config=cfg.to_dict(),
            data_hash=data_hash,
            pretrained=pretrained,
            params=summary["params"],
            mflops=summary["mflops"],
            split=cfg.split,
            test_metrics={"accuracy": metrics["test"]["accuracy"], "weighted_f1": metrics["test"]["weighted"]["f1"]},
            **_localizer(ds.meta),
        )
        if booster is not None:
            booster.save_model(str(tmp / XGB_HEAD))
        atomic_write_json(tmp / "metrics.json", metrics)
        atomic_write_json(tmp / "config.json", cfg.to_dict())
        atomic_write_json(tmp / "split.json", split.to_dict(ds))
        _write_curve(rows, tmp)
        plot_confusion(
            metrics["test"]["confusion"],
            tmp / "confusion.png",
            f"{summary['backbone']}+{cfg.head}, {cfg.split} split test (n={metrics['test']['n']})",
        )
        table = markdown_table({k: metrics[k] for k in parts})
        atomic_write_text(tmp / "summary.md", table + "\n")
        atomic_write_text(tmp / "train.log", "\n".join(log.lines) + "\n")
    if verbose:
        print(table)
    return RunResult(out_dir=out_dir, checkpoint=out_dir / ckpt.name, metrics=metrics)


def _write_curve(rows: list[dict], folder: Path) -> None:
    cols = ["epoch", "train_loss", "train_acc", "val_loss", "val_acc", "lr"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(folder / "curve.csv", buf.getvalue())
    if rows:
        plot_curve(rows, folder / "curve.png")


__all__ = ["TrainConfig", "XGBConfig", "AugmentConfig", "RunResult", "TrainError", "train", "LOSSES", "HEADS"]
