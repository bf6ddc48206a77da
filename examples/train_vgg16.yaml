# Fine-tune VGG-16 (hed) relu2_2 + relu3_3 for rotation alignment under lighting change, on this project's data.
#
#   kornia-lk train --config examples/train_vgg16.yaml
#
# About 18 minutes on a 2-core CPU (bf16 convolutions); outputs in out/train_vgg16: metrics.csv, config.yaml,
# checkpoints/best.ckpt (highest val/success) and checkpoints/last.ckpt. Paths are relative to the repository root
# and read ../shared/data. Held out from training and validation, for the evaluation
# (benchmarks/bench_training.py): webcam courbevoie, Oxford leuven and bikes, HPatches v_churchill.
# Any value can be overridden on the command line, e.g. --trainer.max_time 00:00:05:00 --data.num_workers 2.
seed_everything: 0
trainer:
  default_root_dir: out/train_vgg16
  accelerator: cpu
  devices: 1
  max_time: "00:00:18:00"
  max_epochs: 20
  log_every_n_steps: 10
  num_sanity_val_steps: 0
model:
  pyramid: vgg16
  weights: hed
  levels: [relu2_2, relu3_3]
  freeze: null  # the first block (conv1_1, conv1_2) stays fixed
  warp: rotation
  iterations: [5, 10]  # relu2_2, relu3_3
  lr: 3.0e-5
  weight_decay: 1.0e-4
  precision: bf16
data:
  train_images:
    - ../shared/data/panoramas/openstitching
    - ../shared/data/panoramas/vlfeat
  train_timelapse:
    - ../shared/data/webcam/chamonix
    - ../shared/data/webcam/panorama
  val_timelapse:
    - ../shared/data/webcam/mexico
  size: [224, 224]
  warp: rotation
  magnitude: [0.0, 0.25]  # radians from the identity start
  pairs_per_image: 32
  pairs_per_scene: 128
  photometric: default  # synthetic lighting, blur and noise on the image-folder pairs
  batch_size: 4
  num_workers: 1
  seed: 0
  val_seed: 1
