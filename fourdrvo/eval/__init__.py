"""Evaluation: the pipeline over frame sources and trajectory folders (:mod:`.pipeline`), the
paper's and KITTI's metrics (:mod:`.metrics`), the tables (:mod:`.report`) and the figures
(:mod:`.plots`)."""
