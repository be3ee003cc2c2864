# The bundled demo model (models/demo.pt, bags/README.md): learns the synthetic demo scene from
# scratch on a 2-core CPU in about 15 minutes. Not the paper's settings (config/paper.yaml has those).
# The recipe: the paper's network at a CPU size (resnet18, D 256, 96 px), the continuous 6-D
# rotation target, bf16 training (AMX / AVX512-BF16; use precision: fp32 elsewhere), Adam 1e-3
# with 2 epochs of warm-up and cosine decay over 100 epochs, best.pt chosen on the held-out last
# 10 % of each training sequence (never the test pass).
model:
  variant: neuroloc
  backbone: resnet18
  feat_dim: 256
  input_size: 96
  dropout: 0.2
  rotation: r6d
epochs: 100
batch_size: 32
lr: 0.001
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
