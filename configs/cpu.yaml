# CPU preset: a useful model in well under an hour on 2 cores (see pipelines/train_default/README.md).
# Partial override of the defaults in recon/config.py (ModelConfig, TrainConfig).
model:
  image_height: 96          # paper: 128 x 128; 96 x 128 keeps the 4:3 aspect and costs 0.75x
  image_width: 128
  encoder_width: 32         # paper's ResNet layer1: 64 (2-4x slower on CPU)
  precision: auto           # bfloat16 where the CPU computes it natively, float32 elsewhere
  matching_train: coarse_to_fine   # same matching density in training and at test
  matching_test: coarse_to_fine
train:
  steps: 3500               # the feasibility run: gains over the untrained net came at 2,000-3,500 steps
  batch_size: 2
  lr: 1.0e-3                # deviation from the paper's 1e-4: stable, and best on held-out data in 30 min here
  beta1: 0.9
  beta2: 0.99
  frame_gap: 20
  device: cpu
  num_threads: 1            # one torch thread beat two when the other core was busy (6x)
  checkpoint_every: 250
  log_every: 10
  val_every: 250
  val_pairs: 16
