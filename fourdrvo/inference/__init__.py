"""Inference: a trained checkpoint as a frame-pair / sequence predictor (:mod:`.predictor`), with
the B=1 forward replayed from a CUDA graph on GPUs (:mod:`.graphed`). The network input is made
by ``fourdrvo.data.preprocess``, the same functions the training dataset uses."""
from fourdrvo.inference.predictor import Predictor, load_bidirectional_predictor, load_predictor

__all__ = ["Predictor", "load_bidirectional_predictor", "load_predictor"]
