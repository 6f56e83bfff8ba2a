"""Inference: poses from a trained run. :mod:`.predict` (``Predictor``: image + detections + K → poses),
:mod:`.rerank` (the ``rerank`` rotation decoder), :mod:`.hypotheses` (the file of ``predict --hypotheses K``)
and :mod:`.export` (the ONNX graph and its runtime session). Import the submodules; this package imports
nothing heavy."""
