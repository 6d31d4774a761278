# The recipe of the bundled model (fourdrvo/assets/weights/): 4DRVO-Net trained on synthetic VoD-format
# clips on one GPU inside a fixed time budget (the train stage of tools/gpu_check.sh runs it with --set
# time_limit_min=...). The paper's defaults (Adam, lr 1e-3 decayed x0.1, N = 256, 640x400 images,
# augmentation) except for what a short run needs: short epochs (max_steps_per_epoch) so that the
# learning-rate steps and the checkpoints come often, and batch 16 (on an H100 the step replayed
# from a CUDA graph takes 28.8 ms at batch 16). The bundled file is epoch 48 of a run of this recipe
# (its model card has the commands; they set the same epochs, lr_step, val_every and workers).
epochs: 120
batch_size: 16
lr: 1.0e-3
lr_step: 40
lr_gamma: 0.1
max_steps_per_epoch: 150
workers: 6
val_every: 4
augment: true
seed: 0
