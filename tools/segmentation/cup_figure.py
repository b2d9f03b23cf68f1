"""docs/img/seg-cup.jpg: a cup touching a cracker box, 1 m away (seed 0, the scene of tests/test_split.py's cup
test), views 0 and 2, each row before item 10 (`piece_with_crease` off, left), now (middle) and the ground truth
(right), on the depth image. usage: python tools/segmentation/cup_figure.py docs/img/seg-cup.jpg"""
import sys

import cv2
import numpy as np

from geomdet import Frame
from geomdet.evaluation.segmentation import draw_segmentation
from geomdet.pipeline import Pipeline, ProposalConfig
from geomdet.synth import MeshLibrary, Synthesizer, default_meshes_dir
from geomdet.synth.placement import SceneConfig

syn = Synthesizer(MeshLibrary(default_meshes_dir(), texture_size=256), scene=SceneConfig(touching=True),
                  light_shadows=False)
now, before = Pipeline(), Pipeline(ProposalConfig.from_dict({"split": {"piece_with_crease": False}}))
scene = syn.scene(seed=0, index=0, names=["003_cracker_box", "065-a_cups"])
poses = syn.poses(scene, 4)
rows = []
for k in (0, 2):
    fr = syn.render(scene, poses[k], np.random.default_rng(k))
    frame = Frame.from_arrays(fr.depth, fr.color, syn.camera)
    z = fr.depth.astype(np.float32)  # the depth grid's grey image as background (the colour camera sits 25 mm aside)
    grey = np.clip(255 * (1.0 - (z - z[z > 0].min()) / max(np.ptp(z[z > 0]), 1)), 0, 255) * (z > 0)
    bg = np.repeat(grey[..., None], 3, axis=2).astype(np.uint8)
    a = draw_segmentation(bg, before.detect(frame).labels, fr.mask)
    b = draw_segmentation(bg, now.detect(frame).labels, fr.mask)
    ys, xs = np.nonzero(fr.mask > 0)  # crop to the objects, 60 px around them
    y0, y1 = max(ys.min() - 60, 0), min(ys.max() + 60, fr.mask.shape[0])
    x0, x1 = max(xs.min() - 60, 0), min(xs.max() + 60, fr.mask.shape[1])
    w = a.shape[1] // 2
    rows.append(np.concatenate([a[y0:y1, x0:x1], b[y0:y1, x0:x1], b[y0:y1, w + x0:w + x1]], axis=1))
width = max(r.shape[1] for r in rows)
rows = [cv2.copyMakeBorder(r, 0, 4, 0, width - r.shape[1], cv2.BORDER_CONSTANT) for r in rows]
img = np.concatenate(rows, axis=0)
cv2.imwrite(sys.argv[1], cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
