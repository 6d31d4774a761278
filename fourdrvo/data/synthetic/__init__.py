"""Synthetic View-of-Delft-format data: a world, an ego trajectory, a sensor rig, a 4D radar and a
camera, written in the exact VoD layout so that :class:`fourdrvo.data.vod.VodReader` reads it like
the real thing.

Modules: ``trajectory`` (ego motion, driving styles, scripted manoeuvres), ``scene`` (scene types,
static world and moving objects), ``rig`` (per-clip radar / camera mounting), ``radar`` (detections
drawn anew every scan on the surfaces, noise, Doppler, RCS, clutter, ghosts, sidelobes), ``camera``
(homography renderer), ``writer`` (VoD files, manifest), ``generate`` (clips, domain
randomisation, the dataset, seed spaces), ``cli`` (``fourdrvo synth``). docs/radar-realism.md
describes the radar model and its calibration.
"""
from fourdrvo.data.synthetic.generate import (TEST_SEED_BASE, ClipSimulator, ClipSpec, ClipTruth, SynthConfig,
                                              generate_dataset, load_clip_specs)
from fourdrvo.data.synthetic.radar import PROFILES, RadarProfile

__all__ = ["ClipSimulator", "ClipSpec", "ClipTruth", "SynthConfig", "TEST_SEED_BASE", "generate_dataset",
           "load_clip_specs", "PROFILES", "RadarProfile"]
