"""Evaluation against ground truth: segmentation (`eval-seg`), the recognition suite (`eval`) and real frames
against box labels (`eval-real`)."""
