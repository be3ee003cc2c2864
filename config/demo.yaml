# The bundled demo model (models/demo.pt, bags/README.md): small enough to learn the synthetic
# demo scene in a few minutes on a shared CPU. Not the paper's settings (see `neuroloc train -h`).
model:
  variant: neuroloc
  backbone: resnet18
  feat_dim: 256
  input_size: 96
  dropout: 0.2
epochs: 10
batch_size: 32
lr: 0.001
weight_decay: 0.0
seed: 0
validation: test
validate_every: 4
checkpoint_every: 4
device: cpu
