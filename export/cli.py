"""`edge-export CKPT --out BUNDLE`: turn a training checkpoint into a bundle the runtime loads.

``edge-export keygen --out DIR`` makes the Ed25519 key pair that ``--sign`` uses.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

from edgebc.bc.checkpoint import XGB_HEAD
from edgebc.runtime import manifest
from edgebc.runtime.cli import ArgumentParser, float_in, int_in, progress, run_cli
from edgebc.runtime.outputs import OutputKind, check_output_dir
from edgebc.runtime.stop_hold import CREEP_SPEED_MPS, HOLD_S, LEAD_S, STANDOFF_S, SURE_STOP
from edgebc.runtime.tables import markdown_table

from . import byo
from .errors import ExportError
from .onnx_export import MIN_OPSET
from .quantize import CALIB_METHODS

#: How ``--out`` recognises an earlier bundle it may replace.
BUNDLE_OUTPUT = OutputKind("bundle", manifest.MANIFEST, manifest.FORMAT)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="edge-export", description=(
        "Export a checkpoint (run folder or policy.pt) as a bundle: an MLP head gives an 'onnx' bundle, "
        "an XGBoost head (head.xgb.json beside policy.pt) a 'hybrid' one (ONNX backbone + Treelite/TL2cgen trees). "
        "The export fails, leaving nothing behind, when the bundle decides differently from the checkpoint. "
        "(Make a signing key with: edge-export keygen --out DIR.)"))
    p.add_argument("ckpt", nargs="?", help="run folder or policy.pt written by edge-train (or see --onnx/--torch)")
    p.add_argument(
        "--out", required=True, help="bundle folder to write; an existing one is replaced only if a bundle or empty"
    )
    p.add_argument("--force", action="store_true", help="replace an --out folder that is not a bundle")
    p.add_argument("--name", default=None, help="bundle name in the manifest (default: the folder name)")
    p.add_argument("--int8", action="store_true", help="static int8 quantisation (QDQ, per-channel) of the ONNX graph")
    p.add_argument(
        "--calib",
        default=None,
        metavar="DATASET",
        help="calibration dataset for --int8 (default: the run's saved split)",
    )
    p.add_argument(
        "--calib-method", choices=CALIB_METHODS, default="minmax", help="how activation ranges are calibrated"
    )
    p.add_argument("--calib-size", type=int_in(1, 100_000), default=300, help="calibration frames drawn from --calib")
    p.add_argument(
        "--parity",
        default=None,
        metavar="DATASET",
        help="held-out dataset for the parity check (default: the run's test split, else the calibration set)",
    )
    p.add_argument("--parity-size", type=int_in(1, 1_000_000), default=1000, help="at most this many parity frames")
    p.add_argument(
        "--min-agreement",
        type=float_in(0, 1),
        default=0.99,
        help="fail when any stage agrees on fewer frames than this",
    )
    p.add_argument("--opset", type=int_in(MIN_OPSET), default=MIN_OPSET, help="ONNX opset")
    p.add_argument(
        "--no-compile",
        action="store_true",
        help="hybrid: ship the Treelite checkpoint only (runtime uses treelite.gtil)",
    )
    p.add_argument(
        "--sign",
        metavar="KEY",
        default=None,
        help="sign the manifest with this Ed25519 private key (from edge-export keygen); devices that trust the "
        "public key load the bundle's compiled tree library",
    )
    p.add_argument(
        "--stop-hold",
        nargs="?",
        const=str(HOLD_S),
        metavar="H",
        help="write the manifest's stop_hold section: a device holds the policy's stop for H s (default %(const)s) "
        "after it last said stop while not slower than --stop-hold-speed (edgebc.runtime.stop_hold; what "
        "edge-run --stop-hold drives), as the bundle was judged",
    )
    p.add_argument(
        "--stop-hold-speed",
        metavar="V",
        default=None,
        help=f"with --stop-hold: below V m/s the hold lets go (default {CREEP_SPEED_MPS:g})",
    )
    p.add_argument(
        "--stop-hold-standoff",
        nargs="?",
        const=str(STANDOFF_S),
        metavar="S",
        help="with --stop-hold: the hold's standoff release, so a wait ends: after S s (default %(const)s) stood "
        f"below the creep speed, a stop with p(stop) < {SURE_STOP:g} is asked again of the frame with its tracks "
        "erased, and the scooter edges on as that answer says (edge-run --stop-hold-standoff)",
    )
    p.add_argument(
        "--stop-hold-lead",
        metavar="S",
        default=None,
        help=f"with --stop-hold: the creep test reads the speed S s ahead at the present acceleration (default "
        f"{LEAD_S:g}; 0: the speed as it is), so a scooter pulling away is held before its brake's ramp lets it "
        "overshoot the creep speed (edge-run --stop-hold-lead)",
    )
    p.add_argument("--json", action="store_true", help="print the manifest as JSON instead of the summary table")
    byo.add_arguments(p)
    return p


def _keygen_parser() -> ArgumentParser:
    from edgebc.runtime.signing import PRIVATE_KEY, PUBLIC_KEY

    p = ArgumentParser(
        prog="edge-export keygen",
        description=f"Make an Ed25519 key pair for edge-export --sign: DIR/{PRIVATE_KEY} (private, mode 0600, keep it "
        f"on the exporting host) and DIR/{PUBLIC_KEY} (hand it to devices: --trusted-keys or $EDGEBC_TRUSTED_KEYS). "
        "An existing key is never overwritten.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the key pair (created if missing)")
    return p


def _keygen(argv: Sequence[str]) -> int:
    from edgebc.runtime import signing

    a = _keygen_parser().parse_args(argv)
    priv, pub = signing.generate_keypair(a.out)
    fp = signing.fingerprint(signing.load_public_key(pub))
    print(f"wrote {priv} (private, 0600) and {pub} (public); fingerprint {fp}")
    return 0


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["keygen"]:
        return _keygen(argv[1:])
    args = build_parser().parse_args(argv)
    from .options import options_from_args, stop_hold_from_args

    stop_hold_from_args(args)  # a bad hold fails before any work
    if byo.wants(args):
        inputs = [args.onnx, args.weights, args.xgboost, args.backbone_onnx, args.calib, args.parity, args.sign]
    elif not args.ckpt:
        raise ExportError("nothing to export: give CKPT (a run folder or policy.pt), --onnx, --torch or --xgboost")
    else:
        ckpt = Path(args.ckpt)
        xgb_head = ckpt.with_name(XGB_HEAD) if ckpt.is_file() else None  # read from beside a policy.pt given as a file
        inputs = [ckpt, xgb_head, args.calib, args.parity, args.sign]
    check_output_dir(args.out, BUNDLE_OUTPUT, inputs=inputs, force=args.force)
    from .bundle import export_bundle

    with progress(desc="edge-export", unit="step") as bar:
        started = []

        def on_step(label: str) -> None:
            if started:  # a new stage starting means the previous one is done
                bar.update(1)
            started.append(label)
            bar.set_postfix_str(label)

        if byo.wants(args):
            m = byo.export_from_args(args, on_step)
        else:
            m = export_bundle(args.ckpt, args.out, opset=args.opset, **options_from_args(args, on_step).kwargs())
    if args.json:
        json.dump(m, sys.stdout, indent=2)
        print()
    else:
        print(summary(m, args.out))
    return 0


def summary(m: dict, out) -> str:
    """A short table for people: what was written and how well it agrees."""
    par = m["parity"]
    lines = [
        f"wrote {out}: kind {m['kind']}, {m['precision']}, input "
        f"{m['image_spec']['height']}x{m['image_spec']['width']}",
        f"signed by {m['signer']['fingerprint']}" if m.get("signer") else "unsigned (edge-export --sign KEY signs it)",
        "",
        markdown_table(
            ("artifact", "role", "bytes"),
            [(a["path"], a["role"], f"{a['bytes']:,}") for a in m["artifacts"]],
            align="llr",
        ),
        "",
        f"parity on {par['set']['frames']} frames ({par['set']['kind']}: {par['set']['source']})",
        markdown_table(
            ("check", "vs", "agreement", "max abs prob diff"),
            [(k, c["vs"], f"{c['agreement']:.4f}", f"{c['max_abs_prob_diff']:.2e}") for k, c in par["checks"].items()],
            align="llrr",
        ),
    ]
    if "accuracy" in par:
        lines.append("accuracy: " + ", ".join(f"{k} {v:.4f}" for k, v in par["accuracy"].items()))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("edge-export", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
