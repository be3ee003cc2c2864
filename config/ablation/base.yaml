# The ablation recipe (README "Accuracy check"): the demo's recipe (config/demo.yaml), 60 epochs instead of 100, a budget
# that fits 12 runs (4 variants x 3 seeds) on a 2-core CPU; the variant and seed come from the flags:
#   neuroloc synth out/ablation/scene --seed 5 --frames 150 --size 160x120 --train-sequences 4
#   OMP_NUM_THREADS=1 neuroloc train 7scenes out/ablation/scene --config config/ablation/base.yaml \
#       --variant V --seed S --out out/ablation/V-S
#   neuroloc export out/ablation/V-S/best.pt -o out/ablation/V-S/model.pt
#   neuroloc eval out/ablation/V-S/model.pt 7scenes out/ablation/scene --baselines --out out/ablation/V-S/test
#   neuroloc eval out/ablation/V-S/model.pt 7scenes out/ablation/scene --split train --out out/ablation/V-S/train
# Model selection (best.pt) is on the held-out last 10 % of each training pass, never the test pass.
model:
  backbone: resnet18
  feat_dim: 256
  input_size: 96
  dropout: 0.2
  rotation: r6d
epochs: 60
batch_size: 32
lr: 1.0e-3
weight_decay: 0.0
schedule: cosine
warmup_epochs: 2
precision: bf16
train_crop: random
seed: 0
validation: tail:0.1
validate_every: 5
checkpoint_every: 5
device: cpu
