"""`geomdet eval` on a rendered suite with ProposalConfig overrides (run from the repository root), to compare the
recognition suite's numbers of two proposal configurations on the same render and model.

usage: python tools/segmentation/suite_config.py SUITE_DIR '{"split": {"edge_jump": 0}}'

Prints the overall numbers of the shipped model as JSON, then each scene with proposals matching no object or
object-frames missed or rejected."""
import json
import sys

import geomdet.evaluation.recognition as recognition
import geomdet.pipeline as pipeline
from geomdet.recognition.classifier import Classifier, default_model_dir


def main() -> None:
    config = pipeline.ProposalConfig.from_dict(json.loads(sys.argv[2]))

    class Configured(pipeline.Pipeline):
        def __init__(self, config_=None, **kwargs):
            super().__init__(config, **kwargs)

    pipeline.Pipeline = Configured  # evaluate() imports the Pipeline when it runs
    clf = Classifier.load(str(default_model_dir()))
    result = recognition.evaluate(sys.argv[1], {clf.info.arch: clf}, progress=False)
    print(json.dumps(result["overall"]))
    for s in result["scenes"]:
        m = s["models"][clf.info.arch]
        frames = m["object_frames"]
        if s["false_proposals"] or m["false_proposals"] or frames["rejected"] or frames["missed"]:
            print(s["scene"], s["classes"], "matching no object", s["false_proposals"], "after the glue",
                  m["false_proposals"], m["object_frames"])


if __name__ == "__main__":
    main()
