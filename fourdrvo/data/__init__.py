"""Data layer: the View-of-Delft reader (:mod:`.vod`), the one frame preprocessing shared by
training and inference (:mod:`.preprocess`), the frame-pair dataset for training (:mod:`.pairs`),
the evaluator's frame sources (:mod:`.sources`) and a synthetic VoD-format generator
(:mod:`.synthetic`).

Nothing is imported eagerly: ``vod`` is numpy only, the others bring in torch or opencv.
"""
