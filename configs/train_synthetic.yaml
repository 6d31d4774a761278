# The recipe of the bundled model (fourdrvo/weights/): 4DRVO-Net trained on synthetic VoD-format
# clips on one GPU inside a fixed time budget (the train stage of tools/gpu_check.sh runs it with --set
# time_limit_min=...). The paper's defaults (Adam, lr 1e-3 decayed x0.1, N = 256, 640x400 images,
# augmentation) except for what a short run needs: short epochs (max_steps_per_epoch) so that the
# learning-rate steps and the checkpoints come often, and batch 16, which costs about the same time
# per step as batch 8 on a GPU (the step is launch-bound) for twice the samples.
epochs: 24
batch_size: 16
lr: 1.0e-3
lr_step: 8
lr_gamma: 0.1
max_steps_per_epoch: 150
workers: 2
augment: true
seed: 0
