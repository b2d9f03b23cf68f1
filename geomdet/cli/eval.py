"""`geomdet eval`: recognition over a synthetic scene suite, the paper's Table 1 (geomdet.evaluation.recognition)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..evaluation.recognition import SuiteConfig, evaluate, markdown, render_suite


def add_arguments(p) -> None:
    p.add_argument("--suite", required=True, help="suite folder (sceneNN/ frames + suite.json)")
    p.add_argument("--model", action="append", default=None, metavar="[NAME=]MODEL_DIR",
                   help="model directory, repeatable (default: the shipped model)")
    p.add_argument("--render", action="store_true", help="render the suite into --suite first (geomdet.synth)")
    p.add_argument("--frames", type=int, default=SuiteConfig().frames, help="--render: frames per scene "
                                                                             "(default %(default)s)")
    p.add_argument("--seed", type=int, default=SuiteConfig().seed, help="--render: seed (default %(default)s)")
    p.add_argument("--no-open-set", action="store_true", help="--render: leave out scenes 41-48")
    p.add_argument("--meshes", default=None, help="--render: mesh folder (default $GEOMDET_YCB or ../shared/data/ycb)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads per model")
    p.add_argument("--json", default=None, help="write the full result as JSON here")
    p.add_argument("--markdown", default=None, help="write the table as Markdown here")
    p.add_argument("--device", default="cpu", help="Warp device for proposals and rendering (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..recognition.classifier import Classifier, default_model_dir
    from ..recognition.modelfile import ModelDirError

    try:
        if args.render:
            render_suite(args.suite, SuiteConfig(frames=args.frames, seed=args.seed, open_set=not args.no_open_set),
                         args.meshes, args.device, not args.no_progress)
        models = {}
        for item in args.model or [str(default_model_dir())]:
            name, _, path = item.rpartition("=")
            clf = Classifier.load(path, threads=args.threads)
            models[name or clf.info.arch] = clf
        result = evaluate(args.suite, models, device=args.device, progress=not args.no_progress)
    except (FileNotFoundError, ModelDirError, ValueError) as e:
        print(f"geomdet eval: {e}", file=sys.stderr)
        return 2
    text = markdown(result)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0
