# The recipe of the bundled model (fourdrvo/assets/weights/): 4DRVO-Net trained on synthetic VoD-format
# clips on one GPU inside a fixed time budget (the train stage of tools/gpu_check.sh runs it with --set
# time_limit_min=...; its data stage writes the training data: 120 clips x 80 frames, seed 1, split
# 0.9 / 0.1 / 0). The paper's defaults (Adam, lr 1e-3 decayed x0.1, N = 256, 640x400 images,
# augmentation) except for what a short run needs: short epochs (max_steps_per_epoch) so that the
# learning-rate steps and the checkpoints come often, and batch 16. The augmentation rotates frame
# k+1 only (the defaults: aug_rot_deg 0.5, 0.5, 3 deg, aug_trans 0; a shift would contradict the
# Doppler, and without the rotation the network does not learn to turn; fourdrvo.data.pairs).
epochs: 100
batch_size: 16
lr: 1.0e-3
lr_step: 40
lr_gamma: 0.1
max_steps_per_epoch: 150
workers: 6
val_every: 5
augment: true
seed: 0
