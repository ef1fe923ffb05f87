"""``edge-train``: train a policy on a dataset, or ``edge-train eval CKPT DATASET`` to score one."""
from __future__ import annotations

import json
import sys
from dataclasses import fields
from pathlib import Path
from typing import Sequence

from edgebc.runtime.atomic import atomic_write_json
from edgebc.runtime.cli import ArgumentParser, run_cli

from .backbones import backbone_names
from .data import SPLITS


def _train_parser() -> ArgumentParser:
    from .augment import AugmentConfig
    from .train import HEADS, LOSSES, TrainConfig

    d = TrainConfig()
    p = ArgumentParser(prog="edge-train", description="Train a behavior-cloning policy on a path-image dataset. "
                       "(Score a checkpoint with: edge-train eval CKPT DATASET.)")
    p.add_argument("dataset", help="dataset folder (from edge-collect) or a reference CSV file,fwd,left,right,stop")
    p.add_argument("--out", default="runs/latest", help="run folder to write (replaced atomically)")
    p.add_argument("--backbone", default=d.backbone, choices=backbone_names())
    p.add_argument(
        "--head", default=d.head, choices=HEADS, help="xgboost: trees on the trained backbone's frozen embeddings"
    )
    p.add_argument(
        "--epochs", type=int, default=d.epochs, help="0 = no end-to-end training (frozen --weights/--init backbone)"
    )
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (one-cycle schedule, AdamW)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=None, help="torch/xgboost threads (default: torch's)")
    p.add_argument("--patience", type=int, default=d.patience, help="early stopping: epochs without a better val loss")
    p.add_argument(
        "--split",
        default=d.split,
        choices=SPLITS,
        help="route: hold out whole episodes; random: stratified 75/15/10 frames",
    )
    p.add_argument("--input-size", type=int, default=None, help="reference backbones' input size (default 224)")
    p.add_argument(
        "--hidden", type=int, default=None, help="MLP head width (default: the backbone's; 64 edgecnn, 512 reference)"
    )
    p.add_argument("--dropout", type=float, default=d.dropout)
    p.add_argument("--weights", default=None, help="local backbone state dict (.pt); nothing is downloaded")
    p.add_argument("--init", default=None, help="start from this trained checkpoint (policy.pt or run folder)")
    p.add_argument("--loss", default=d.loss, choices=sorted(LOSSES))
    p.add_argument("--label-smoothing", type=float, default=d.label_smoothing)
    p.add_argument("--focal-gamma", type=float, default=d.focal_gamma)
    p.add_argument("--class-weights", default=d.class_weights, choices=("none", "balanced"))
    p.add_argument("--no-augment", action="store_true", help="train on the frames as they are")
    p.add_argument(
        "--hflip",
        type=float,
        default=AugmentConfig().p_hflip,
        help="probability of a mirrored frame with left/right swapped",
    )
    p.add_argument("--xgb-depth", type=int, default=d.xgb.max_depth)
    p.add_argument("--xgb-rounds", type=int, default=d.xgb.n_estimators)
    p.add_argument("--images-dir", default=None, help="image folder for a reference CSV (default: beside the CSV)")
    p.add_argument("--config", default=None, help="a config.json from an earlier run; flags given here override it")
    return p


def _eval_parser() -> ArgumentParser:
    p = ArgumentParser(
        prog="edge-train eval", description="Score a checkpoint on a dataset (all frames) with edge-train's metrics."
    )
    p.add_argument("checkpoint", help="policy.pt or a run folder")
    p.add_argument("dataset", help="dataset folder or reference CSV")
    p.add_argument("--out", default=None, help="write the metrics JSON here (default: print it)")
    p.add_argument("--images-dir", default=None)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--threads", type=int, default=None)
    return p


def _config_from_args(a, argv: Sequence[str]):
    from .train import TrainConfig, TrainError

    if a.config:
        try:
            cfg = TrainConfig.from_dict(json.loads(Path(a.config).read_text()))
        except (OSError, ValueError, TypeError) as e:
            raise TrainError(f"{a.config} is not a readable edge-train config.json ({e})") from None
    else:
        cfg = TrainConfig()
    given = {tok.split("=")[0].lstrip("-").replace("-", "_") for tok in argv if tok.startswith("--")}
    names = {f.name for f in fields(TrainConfig)}
    for k, v in vars(a).items():
        if k in names and (k in given or not a.config):
            setattr(cfg, k, v)
    if "no_augment" in given or not a.config:
        cfg.augment.enabled = not a.no_augment
    if "hflip" in given or not a.config:
        cfg.augment.p_hflip = a.hflip
    if not a.config or "xgb_depth" in given:
        cfg.xgb.max_depth = a.xgb_depth
    if not a.config or "xgb_rounds" in given:
        cfg.xgb.n_estimators = a.xgb_rounds
    return cfg


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["eval"]:
        a = _eval_parser().parse_args(argv[1:])
        import torch

        from .evaluate import evaluate_checkpoint
        from .metrics import markdown_table

        if a.threads:
            torch.set_num_threads(a.threads)
        m = evaluate_checkpoint(a.checkpoint, a.dataset, images_dir=a.images_dir, batch_size=a.batch_size)
        if a.out:
            atomic_write_json(a.out, m)
            print(markdown_table({"all": m}))
            print(f"wrote {a.out}")
        else:
            print(json.dumps(m, indent=2))
        return 0
    a = _train_parser().parse_args(argv)
    from .train import train

    cfg = _config_from_args(a, argv)
    r = train(cfg, a.dataset, a.out)
    print(f"wrote {r.out_dir} (policy.pt, metrics.json, confusion.png, curve.csv/png, split.json, config.json)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-train", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
