"""fourdrvo: 4DRVO-Net (4D radar + camera odometry) on C++/CUDA point-cloud ops.

The op library lives in the separate package ``fourdrvo_ops`` (importable on its own); this package
holds the model, the data readers, training, evaluation, baselines and the command line.
"""
__version__ = "0.1.0"
