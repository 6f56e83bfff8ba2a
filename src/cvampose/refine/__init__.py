"""Render-and-compare after the heads: candidate poses of a detection scored against the image with the
object's model (:mod:`cvampose.refine.score`), the best refined by a local search (:mod:`cvampose.refine.search`).
"""
