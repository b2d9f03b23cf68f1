"""Work folders of the effnet recipe (README.md), and the repository on sys.path, for every script here."""
import os
import sys

WORK = os.environ.get("GEOMDET_WORK", "/tmp/h4")  # renders, caches, packs
PACK = os.environ.get("GEOMDET_PACK", os.path.join(WORK, "pack"))
CROPS = os.environ.get("GEOMDET_CROPS", "/tmp/ds_final")  # the single-object crop dataset of geomdet collect
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))
