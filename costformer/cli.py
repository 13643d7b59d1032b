"""The ``costformer`` command line.

Each sub-command lives in the module that does its work and exposes
``add_arguments(parser)`` and ``run(args) -> int``; this file only lists them, so adding a
command is one line in ``COMMANDS`` and never touches another command.

Errors: bad input (the package raises ``ValueError`` for it — :class:`~costformer.data.FormatError`,
:class:`~costformer.checkpoint.CheckpointError` and the checks of every command — and
:class:`~costformer.backend.BackendUnavailable`, and a forward that does not fit the device even on
``infer``'s memory fallback, :class:`~costformer.eval.infer.DoesNotFit`) prints one line ``costformer <cmd>: error: ...`` and
exits with 2, as argparse does for a bad flag; ``COSTFORMER_DEBUG=1`` shows the traceback instead.
Anything else (an internal bug) keeps its traceback. Warnings print as ``costformer <cmd>: warning: ...``. Ctrl-C prints one line and exits with 130
(checkpoints and outputs are written to a temporary name and renamed, so none is left half-written).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

DEBUG_ENV = "COSTFORMER_DEBUG"

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "params": ("costformer.models.summary", "print the parameter count of every model"),
    "render": ("costformer.data.synthetic", "render a synthetic scene with exact ground truth"),
    "infer": ("costformer.eval.infer", "depth and confidence maps of a scene from a model"),
    "fuse": ("costformer.eval.fusion", "fuse depth maps into a coloured point cloud"),
    "evaluate": ("costformer.eval.evaluate", "depth-map and point-cloud metrics (DTU, F-score)"),
    "demo": ("costformer.demo", "render an unseen synthetic scene, run the shipped weights, fuse and score it"),
    "train": ("costformer.train", "train a model (one GPU, several through torchrun, or the CPU); resumable"),
    "convert": ("costformer.published", "write a costformer checkpoint from a backbone's published weights (PatchmatchNet's params or TorchScript file)"),
    "colmap2mvs": ("costformer.data.colmap", "turn a COLMAP model (text or binary) and its images into a scene folder (images, cams, pair.txt)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="costformer",
        description="CostFormer multi-view stereo: models, kernels and the MVS pipeline.",
        epilog=f"Bad input exits with status 2 and a one-line error; {DEBUG_ENV}=1 shows the traceback.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip().splitlines()[0])
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .backend import BackendUnavailable, get_backend
    from .eval.infer import DoesNotFit

    args = build_parser().parse_args(argv)
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")

    def show_warning(message, category, filename, lineno, file=None, line=None):
        print(f"costformer {args.command}: warning: {message}", file=sys.stderr)

    try:
        with warnings.catch_warnings():
            if not debug:
                warnings.showwarning = show_warning
            get_backend()  # a bad COSTFORMER_BACKEND fails here, not in the middle of the work
            return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"\ncostformer {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, BackendUnavailable, DoesNotFit) as e:  # bad input: say what, not where in our code
        if debug:
            raise
        print(f"costformer {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
