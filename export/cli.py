"""``cade-export``: checkpoint -> ONNX bundle, water segmenter training, the default bundle.

Sub-commands::

    cade-export bundle CHECKPOINT --out DIR [--segmenter SEG.onnx | --segmenter-checkpoint
                       SEG.pt] [--archive] [--interim-note TEXT] [shield options]
    cade-export segmenter [--out runs/segmenter] [--data DIR --split FILE]
                          [--init SEG.pt | SEG.onnx | BUNDLE] [training options]
    cade-export set-segmenter BUNDLE (--segmenter-checkpoint SEG.pt | --segmenter SEG.onnx |
                              --from-bundle OTHER)
    cade-export quantize-segmenter BUNDLE [--data DIR --split FILE] [--renders 64]
    cade-export set-water-rule BUNDLE (--frames N | --off)
    cade-export perception BUNDLE --data DIR --out OUT [--split FILE --part test]
                           [--subset NAME=STEMS.txt ...]
    cade-export default-bundle [--out runtime/bundles/default] [--checkpoint CKPT] ...
    cade-export parity BUNDLE CHECKPOINT
    cade-export cost-model CHECKPOINT --out CKPT [--episodes 600] [--discount 0.7] ...

Errors in the input (missing files, wrong checkpoint, bad option values) end with a one-line
message on stderr and exit status 2; a bundle that fails its parity check exits 1.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import sys
import textwrap
import types
import typing
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

from cade.exit_codes import ExitCode
from cade.manifest import WATER_FRAMES_MAX, BundleError, Interim, ShieldParams


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each dataclass field (CleanRL-style argument docs)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:], strict=False):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)):
            docs[prev.target.id] = " ".join(str(node.value.value).split())
    return docs


def _comma_list(typ: type) -> Any:
    def parse(text: str) -> tuple:
        try:
            return tuple(typ(x) for x in text.split(",") if x.strip())
        except ValueError:
            msg = f"not a comma list of {typ.__name__}: {text!r}"
            raise argparse.ArgumentTypeError(msg) from None
    return parse


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()
                       ) -> None:
    """One ``--flag`` per field of ``cls`` with its type, default and docstring."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not MISSING else None
        typ = hints[f.name]
        if isinstance(typ, types.UnionType):  # "str | None"
            typ = next(t for t in typing.get_args(typ) if t is not type(None))
        if typ is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=docs.get(f.name, ""))
        elif typing.get_origin(typ) is tuple:  # "tuple[float, ...]": a comma list
            parser.add_argument(flag, type=_comma_list(typing.get_args(typ)[0]),
                                default=default, metavar=f.name.upper(),
                                help=docs.get(f.name, "") + " (comma list; default: "
                                + ",".join(f"{x:g}" for x in default or ()) + ")")
        else:
            parser.add_argument(flag, type=typ, default=default, metavar=f.name.upper(),
                                help=docs.get(f.name, "") + " (default: %(default)s)")


def _build_parser() -> argparse.ArgumentParser:
    from cade.export.cost_model import CostModelArgs
    from cade.export.default_bundle import DefaultBundleArgs
    from cade.export.quantize import QuantizeArgs
    from cade.export.segmenter import SegmenterArgs
    from cade.runtime.models import SEGMENTER_PRECISIONS

    p = argparse.ArgumentParser(prog="cade-export", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bundle", help="export a CADE checkpoint to an ONNX model bundle")
    b.add_argument("checkpoint", type=Path, help="cade-checkpoint/1 file (cade-train output)")
    b.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    seg = b.add_mutually_exclusive_group()
    seg.add_argument("--segmenter", type=Path, help="segmenter.onnx to include (its "
                     "metrics.json sibling, if any, gives the held-out IoU)")
    seg.add_argument("--segmenter-checkpoint", type=Path,
                     help="segmenter.pt (cade-export segmenter) to export and include, with "
                     "parity recorded")
    b.add_argument("--archive", action="store_true", help="also write DIR.tar.gz")
    b.add_argument("--interim-note", default=None,
                   help="mark the bundle interim (not from the full training budget), with why")
    sd = ShieldParams()
    b.add_argument("--shield-horizon", type=int, default=None,
                   help="shield horizon (default: the checkpoint's safety_horizon, else "
                   f"{sd.horizon})")
    b.add_argument("--shield-samples", type=int, default=None,
                   help=f"shield samples (default: checkpoint's, else {sd.samples})")
    b.add_argument("--shield-threshold", type=float, default=None,
                   help=f"shield cost threshold (default: checkpoint's, else {sd.threshold})")
    b.add_argument("--block-backward", action=argparse.BooleanOptionalAction, default=None,
                   help="block the backward action (default: the checkpoint config's)")

    s = sub.add_parser("segmenter", help="train the water segmenter and export segmenter.onnx")
    add_dataclass_args(s, SegmenterArgs)

    r = sub.add_parser("set-segmenter", help="replace the segmenter of a bundle directory, "
                       "keeping its other models")
    r.add_argument("bundle", type=Path, help="bundle directory (rewritten in place)")
    rs = r.add_mutually_exclusive_group(required=True)
    rs.add_argument("--segmenter", type=Path, help="segmenter.onnx (its metrics.json sibling, "
                    "if any, gives the IoU and what it was trained on)")
    rs.add_argument("--segmenter-checkpoint", type=Path,
                    help="segmenter.pt (cade-export segmenter), parity recorded")
    rs.add_argument("--from-bundle", type=Path, help="another bundle whose segmenter (with its "
                    "manifest section: IoU, what it was trained on) to take")

    a = sub.add_parser("average-segmenters", help="one segmenter whose weights are the mean of "
                       "several fine-tuned from one start (a model soup; docs/perception.md)")
    a.add_argument("inputs", type=Path, nargs="+",
                   help="segmenter.onnx files or bundle directories (two or more)")
    a.add_argument("--out", type=Path, required=True,
                   help="output folder: segmenter.onnx and metrics.json")
    a.add_argument("--weights", type=float, nargs="+", default=[],
                   help="one weight per input (> 0; default: all equal)")
    a.add_argument("--data", type=Path, help="labelled folder whose --split test images "
                   "measure the result (recorded for set-segmenter)")
    a.add_argument("--split", type=Path, help="split file of --data")

    q = sub.add_parser("quantize-segmenter", help="add the segmenter's 8-bit twin "
                       "(segmenter_int8.onnx, which the runtime then runs) to a bundle directory")
    q.add_argument("bundle", type=Path, help="bundle directory (rewritten in place)")
    add_dataclass_args(q, QuantizeArgs, skip=("bundle",))

    w = sub.add_parser("set-water-rule", help="turn the shield's water rule of a bundle "
                       "directory on or off, keeping its models")
    w.add_argument("bundle", type=Path, help="bundle directory (rewritten in place)")
    ws = w.add_mutually_exclusive_group(required=True)
    ws.add_argument("--frames", type=_water_frames,
                    help=f"observations the rule remembers (1-{WATER_FRAMES_MAX})")
    ws.add_argument("--off", action="store_true", help="no water rule")

    e = sub.add_parser("perception", help="evaluate a bundle's segmenter (and the policy's "
                       "decisions) on an image/mask folder")
    e.add_argument("bundle", type=Path, help="bundle directory or archive")
    e.add_argument("--data", type=Path, required=True,
                   help="folder with images/<stem>.<jpg|png> and masks/<stem>.png (0/255)")
    e.add_argument("--out", type=Path, required=True, help="output folder (table, picture)")
    e.add_argument("--split", default=None, help="split file (JSON with train/test stems)")
    e.add_argument("--part", default="test", choices=("train", "test"),
                   help="which part of --split to evaluate (default: %(default)s)")
    e.add_argument("--subset", action="append", default=[], metavar="NAME=FILE",
                   help="also report the images listed (one stem a line) in FILE as NAME")
    e.add_argument("--segmenter-precision", default="auto", choices=SEGMENTER_PRECISIONS,
                   help="which segmenter: auto = the 8-bit twin when the bundle has one (what "
                   "the runtime runs), else segmenter.onnx (default: %(default)s)")

    d = sub.add_parser("default-bundle", help="(re)build the bundle shipped in runtime/bundles/"
                       "default (interim behaviour cloning unless --checkpoint is given)")
    add_dataclass_args(d, DefaultBundleArgs)

    cm = sub.add_parser("cost-model", help="refit a river checkpoint's SDM and cost estimator on "
                        "violation-to-go labels; prints the held-out classifier report")
    cm.add_argument("checkpoint", type=Path, help="river checkpoint (cade-train output)")
    cm.add_argument("--out", type=Path, required=True, help="checkpoint to write")
    add_dataclass_args(cm, CostModelArgs)

    c = sub.add_parser("parity", help="compare a bundle with the checkpoint it came from")
    c.add_argument("bundle", type=Path)
    c.add_argument("checkpoint", type=Path)
    return p


def _cmd_bundle(ns: argparse.Namespace) -> int:
    from cade.contract import StepSizes
    from cade.export.bundle import SegmenterSource, export_bundle, shield_defaults
    from cade.export.cade.network import load_checkpoint

    seg = None
    if ns.segmenter or ns.segmenter_checkpoint:
        seg = SegmenterSource(checkpoint=ns.segmenter_checkpoint, onnx=ns.segmenter)
    steps = None if ns.block_backward is None else StepSizes(block_backward=ns.block_backward)
    interim = None if ns.interim_note is None else Interim(is_interim=True, note=ns.interim_note)
    _, ckpt = load_checkpoint(ns.checkpoint)
    shield = shield_defaults(ckpt, horizon=ns.shield_horizon, samples=ns.shield_samples,
                             threshold=ns.shield_threshold)
    path = export_bundle(ns.checkpoint, ns.out, segmenter=seg, steps=steps, shield=shield,
                         interim=interim, archive=ns.archive)
    print(f"wrote bundle {path} (parity with the checkpoint: ok)")
    return 0


def _cmd_segmenter(ns: argparse.Namespace) -> int:
    from cade.export.segmenter import SegmenterArgs, run

    args = SegmenterArgs(**{f.name: getattr(ns, f.name) for f in fields(SegmenterArgs)})
    metrics = run(args)
    for name in ("heldout_renders", "real_test"):
        if name in metrics:
            m = metrics[name]
            print(f"{name}: mean pixel IoU {m['pixel_iou']:.3f}, patch IoU {m['patch_iou']:.3f} "
                  f"({m['images']} images)")
    print(f"wrote {args.out}/segmenter.onnx and {args.out}/segmenter.pt")
    return 0


def _cmd_set_segmenter(ns: argparse.Namespace) -> int:
    from cade.export.bundle import SegmenterSource, replace_segmenter

    path = replace_segmenter(ns.bundle, SegmenterSource(checkpoint=ns.segmenter_checkpoint,
                                                        onnx=ns.segmenter, bundle=ns.from_bundle))
    print(f"wrote the segmenter into {path} (bundle check: ok)")
    return 0


def _cmd_average_segmenters(ns: argparse.Namespace) -> int:
    from cade.export.segmenter_average import AverageArgs, average_segmenters

    m = average_segmenters(AverageArgs(ns.inputs, ns.out, ns.weights, ns.data, ns.split))
    test = m.get("real_test")
    iou = (f"; test split pixel IoU {test['pixel_iou']:.3f}, patch IoU {test['patch_iou']:.3f}"
           if test else "")
    print(f"wrote {ns.out}/segmenter.onnx and metrics.json (mean of {len(ns.inputs)}){iou}")
    return 0


def _cmd_quantize_segmenter(ns: argparse.Namespace) -> int:
    from cade.export.quantize import QuantizeArgs, quantize_segmenter

    r = quantize_segmenter(QuantizeArgs(**{f.name: getattr(ns, f.name)
                                           for f in fields(QuantizeArgs)}))
    print(f"wrote {ns.bundle}/segmenter_int8.onnx (bundle check: ok): water masks agree with "
          f"segmenter.onnx on {r['mask_agreement']:.2%} of the held-out pixels (lowest frame "
          f"{r['min_mask_agreement']:.2%}); {r['fp32_ms']:.2f} -> {r['int8_ms']:.2f} ms a frame "
          "here")
    return 0


def _water_frames(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= WATER_FRAMES_MAX:
        raise argparse.ArgumentTypeError(
            f"must be an integer from 1 to {WATER_FRAMES_MAX}, got {text!r}")
    return int(text)


def _cmd_set_water_rule(ns: argparse.Namespace) -> int:
    from cade.export.bundle import set_water_rule

    path = set_water_rule(ns.bundle, None if ns.off else ns.frames)
    state = "off" if ns.off else f"{ns.frames} frames"
    print(f"water rule {state} in {path} (bundle check: ok)")
    return 0


def _cmd_perception(ns: argparse.Namespace) -> int:
    from cade.export.perception_eval import run

    subsets = {}
    for item in ns.subset:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--subset {item!r}: expected NAME=FILE")
        subsets[name] = path
    summary = run(ns.bundle, ns.data, ns.out, ns.split, ns.part, subsets,
                  ns.segmenter_precision)
    from cade.export.perception_eval import table

    print(f"segmenter: {summary['segmenter']}")
    print(table(summary["rows"]), end="")
    print(f"wrote {ns.out}/summary.md, per_image.csv, strips.png")
    return 0


def _cmd_default_bundle(ns: argparse.Namespace) -> int:
    from cade.export.default_bundle import DefaultBundleArgs, build

    args = DefaultBundleArgs(**{f.name: getattr(ns, f.name) for f in fields(DefaultBundleArgs)})
    path = build(args)
    print(f"wrote default bundle {path}")
    return 0


def _cmd_cost_model(ns: argparse.Namespace) -> int:
    from cade.export.cost_model import CostModelArgs, run

    kw = {f.name: getattr(ns, f.name) for f in fields(CostModelArgs)}
    result = run(ns.checkpoint, ns.out, CostModelArgs(**kw))
    for k in ("k=1", "k=3", "k=5"):
        rep = result["heldout"]["sdm_prediction"][k]
        print(f"held-out {k}: ROC AUC {rep['auc']:.3f}, precision {rep['precision']:.3f}, "
              f"recall {rep['recall']:.3f} (SDM prediction, threshold {result['threshold']:.3f})")
    cf = result["heldout"]["sdm_prediction"].get("counterfactual")
    if cf:
        print(f"held-out counterfactual precision {cf['precision']:.3f}, recall "
              f"{cf['recall']:.3f} ({cf['firing']} of {result['heldout']['steps']} steps fire)")
    print(f"wrote {ns.out}")
    return 0


def _cmd_parity(ns: argparse.Namespace) -> int:
    from cade.export.bundle import parity_report

    report = parity_report(ns.bundle, ns.checkpoint)
    print(report.text())
    return ExitCode.OK if report.ok else ExitCode.FAILED


COMMANDS: dict[str, Any] = {"bundle": _cmd_bundle, "segmenter": _cmd_segmenter,
                            "perception": _cmd_perception, "set-segmenter": _cmd_set_segmenter,
                            "set-water-rule": _cmd_set_water_rule,
                            "quantize-segmenter": _cmd_quantize_segmenter,
                            "average-segmenters": _cmd_average_segmenters,
                            "default-bundle": _cmd_default_bundle, "parity": _cmd_parity,
                            "cost-model": _cmd_cost_model}


def main(argv: list[str] | None = None) -> int:
    ns = _build_parser().parse_args(argv)
    try:
        return COMMANDS[ns.command](ns)
    except (ValueError, BundleError, FileNotFoundError) as e:
        print(f"cade-export {ns.command}: error: {e}", file=sys.stderr)
        return ExitCode.USAGE
    except RuntimeError as e:
        print(f"cade-export {ns.command}: {e}", file=sys.stderr)
        return ExitCode.FAILED


if __name__ == "__main__":
    sys.exit(main())
