"""Synthetic View-of-Delft-format data: a world, an ego trajectory, a 4D radar and a camera, written
in the exact VoD layout so that :class:`fourdrvo.data.vod.VodReader` reads it like the real thing.

Modules: ``trajectory`` (ego motion), ``scene`` (static world and moving objects), ``radar``
(detections, noise, Doppler, RCS, clutter, ghosts), ``camera`` (homography renderer), ``writer``
(VoD files), ``generate`` (clips and the dataset), ``cli`` (``fourdrvo synth``).
"""
from fourdrvo.data.synthetic.generate import ClipSimulator, ClipTruth, SynthConfig, generate_dataset
from fourdrvo.data.synthetic.radar import PROFILES, RadarProfile

__all__ = ["ClipSimulator", "ClipTruth", "SynthConfig", "generate_dataset", "PROFILES", "RadarProfile"]
