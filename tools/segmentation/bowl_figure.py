"""docs/img/seg-bowl.jpg: synthetic scenes of a bowl touching another object (seed 7, the scenes of
tests/test_split.py's bowl test), each row without the concave-patch rule (left), with it (middle) and the ground
truth (right). usage: python tools/segmentation/bowl_figure.py docs/img/seg-bowl.jpg"""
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
now, before = Pipeline(), Pipeline(ProposalConfig.from_dict({"split": {"patch_reach": 0}}))
rows = []
for other, index in [("005_tomato_soup_can", 0), ("008_pudding_box", 2)]:
    scene = syn.scene(seed=7, index=index, names=["024_bowl", other])
    fr = syn.render(scene, syn.poses(scene, 1)[0], np.random.default_rng(index))
    frame = Frame.from_arrays(fr.depth, fr.color, syn.camera)
    # the depth grid's grey image as background (the colour camera sits 25 mm aside)
    z = fr.depth.astype(np.float32)
    grey = np.clip(255 * (1.0 - (z - z[z > 0].min()) / max(np.ptp(z[z > 0]), 1)), 0, 255) * (z > 0)
    bg = np.repeat(grey[..., None], 3, axis=2).astype(np.uint8)
    a = draw_segmentation(bg, before.detect(frame).labels, fr.mask)
    b = draw_segmentation(bg, now.detect(frame).labels, fr.mask)
    rows.append(np.concatenate([a[:, : a.shape[1] // 2], b], axis=1))
img = np.concatenate(rows, axis=0)
img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
cv2.imwrite(sys.argv[1], cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
